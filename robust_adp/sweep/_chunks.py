"""Sweeps from a spec on disk: one zarr store filled block by block, resumable, sharded,
merged and exported.

The driver reads and checks the spec, lays out `OUT/results.zarr` (`_store`), and runs the
`BlockTask`s that have no marker yet: in this process one after another, or as Dask tasks
(`_dask`). A rerun skips the blocks whose markers exist, so a killed sweep resumes; shards
(`--shard I/N`) run the blocks whose number is `I` modulo `N`, into one shared directory or
into their own, which `merge` combines.
"""

import json
import time
from pathlib import Path

import numpy as np

from .. import _phases as phases
from .._atomic import Interrupted, atomic_file, remove_temporaries, write_text
from . import _store
from ._metadata import apply_attributes
from ._results import grid_coordinates
from ._spec import SpecError
from ._summary import paired_comparison, summarise
from ._sweep import block_dataset, placeholder_results, sweep_attributes
from ._tasks import BlockTask, Prepared, prepare, remember, run_task

__all__ = ["export", "merge", "paired_comparison", "read_manifest", "run_sweep", "summarise"]

# The keys of `sweep.json` and their types.
_MANIFEST = {
    "fingerprint": str,
    "name": str,
    "variants": int,
    "grid_axes": list,
    "random_axes": list,
    "bases": list,
}


def read_manifest(directory: Path) -> dict:
    """The `sweep.json` of a sweep directory, checked: `SpecError` (one line) where it is
    missing, is not JSON or lacks one of its keys."""
    path = Path(directory) / "sweep.json"
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise SpecError(f"{directory}: no sweep.json (not a sweep directory)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise SpecError(f"{path}: unreadable ({error}); not a sweep's manifest") from None
    if not isinstance(manifest, dict):
        raise SpecError(f"{path}: not a sweep's manifest (a JSON object)")
    for key, kind in _MANIFEST.items():
        if not isinstance(manifest.get(key), kind):
            raise SpecError(f"{path}: not a sweep's manifest (no {kind.__name__} {key!r})")
    return manifest


def tasks(prepared: Prepared, spec_path, overrides, out_dir) -> list[BlockTask]:
    """Every block of every base, numbered base after base."""
    out, number = [], 0
    for label, plan in prepared.plans.items():
        for block in range(plan.grid.num_blocks):
            spec = str(Path(spec_path).absolute())
            out.append(
                BlockTask(
                    spec, tuple(overrides), str(Path(out_dir).absolute()), label, block, number
                )
            )
            number += 1
    return out


def layout(prepared: Prepared, spec_text: str, overrides) -> object:
    """The store's whole dataset, lazily filled (`_store.template`): every variable at the
    grid's full shape (with `base` first for labelled bases), chunked one block per chunk;
    the coordinates; the ideal weights; and the attributes (CF conventions, the spec's text,
    each base's resolved config, the fingerprint, the provenance, the Monte Carlo seed)."""
    labels = list(prepared.plans)
    first = prepared.plans[labels[0]]
    grid = first.grid
    proto = _variables_of_every_base(prepared)
    sizes = dict(zip(grid.names, grid.shape, strict=True))
    chunks = dict(zip(grid.names, grid.block, strict=True))
    coords = {k: v for k, v in proto.coords.items() if k not in grid_coordinates(grid)}
    coords.update(grid_coordinates(grid))
    if prepared.labelled:
        proto = proto.expand_dims("base")
        sizes["base"], chunks["base"] = len(labels), 1
        coords["base"] = ("base", np.array(labels, dtype=object))
        for name, (dimension, values) in grid_coordinates(grid).items():
            per_base = [grid_coordinates(p.grid)[name][1] for p in prepared.plans.values()]
            if not all(np.array_equal(values, other) for other in per_base):
                coords[name] = (("base", dimension), np.stack(per_base))
    attrs = sweep_attributes(first, "monte_carlo.seed") | {
        "title": prepared.spec.name,
        "description": prepared.spec.description,
        "fingerprint": prepared.digest,
        "sweep_spec": spec_text,
        "sweep_overrides": json.dumps(list(overrides)),
        "base_configs": json.dumps({k: s.raw for k, s in prepared.studies.items()}),
        "bases": json.dumps(labels),
        "num_blocks": sum(p.grid.num_blocks for p in prepared.plans.values()),
    }
    dataset = _store.template(proto, sizes, chunks, coords, attrs)
    ideal = [p.ideal_weights for p in prepared.plans.values()]
    if ideal[0] is not None and "weight" in dataset.dims:
        attributes = first.layout.attributes["ideal_weights"]
        if prepared.labelled and not all(np.array_equal(ideal[0], w) for w in ideal):
            dataset["ideal_weights"] = (("base", "weight"), np.stack(ideal), attributes)
        else:
            dataset["ideal_weights"] = ("weight", ideal[0], attributes)
    coordinates = dataset.drop_vars(list(dataset.data_vars))
    apply_attributes(coordinates, first.layout.attributes)
    for name, variable in coordinates.variables.items():
        dataset[name].attrs.update(variable.attrs)
    return dataset


def _variables_of_every_base(prepared: Prepared):
    """A block's dataset holding every variable of any base (bases whose loops differ keep
    different states): each as its first base gives it. `SpecError` where two bases give one
    name different dimensions or sizes (weights of different lengths, say)."""
    merged, source = None, {}
    for label, plan in prepared.plans.items():
        rows = len(plan.grid.rows(0))
        reasons = np.full(rows, "", dtype=object).astype(str)
        proto = block_dataset(plan, 0, placeholder_results(plan, rows), reasons)
        proto = proto.drop_vars(["ideal_weights"], errors="ignore")
        if merged is None:
            merged, source = proto, dict.fromkeys(proto.data_vars, label)
            continue
        for name, variable in proto.data_vars.items():
            if name not in merged:
                merged[name], source[name] = variable.variable, label
                continue
            known = merged[name]
            if known.dims != variable.dims or known.shape != variable.shape:
                raise SpecError(
                    f"base {label!r}: {name} has dimensions {dict(variable.sizes)} where base "
                    f"{source[name]!r} has {dict(known.sizes)}; run them as separate sweeps"
                )
    return merged


def _manifest(prepared: Prepared, blocks: int) -> dict:
    plan = next(iter(prepared.plans.values()))
    dims = plan.grid.dimensions
    return {
        "fingerprint": prepared.digest,
        "name": prepared.spec.name,
        "variants": sum(len(p.grid.values) for p in prepared.plans.values()),
        "grid_axes": [d.name for d in dims if d.kind != "sample"],
        "random_axes": [n for d in dims if d.kind == "sample" for n in d.coordinates],
        "bases": list(prepared.plans),
        "blocks": blocks,
        "store": _store.STORE,
    }


def _check_holds(out_dir: Path, digest: str) -> None:
    """Refuse `out_dir` where it holds another sweep (its manifest or store)."""
    different = SpecError(
        f"{out_dir} holds a sweep from a different spec or base config; "
        "use another --out or remove it"
    )
    if (out_dir / "sweep.json").exists() and read_manifest(out_dir)["fingerprint"] != digest:
        raise different
    if _store.store_path(out_dir).exists():
        if _store.read_attributes(out_dir).get("fingerprint") != digest:
            raise different


def run_sweep(
    spec_path,
    out_dir,
    *,
    overrides=(),
    shard=(0, 1),
    devices=None,
    echo=print,
    client=None,
):
    """Run (or resume) the sweep a spec file describes; returns the results (`xarray.Dataset`,
    loaded) once every block is done (None while other shards' blocks are missing).

    Each base config is one grid of variants (the same axes and samples), run block by block
    (`spec.chunk_size` variants at most), each block on `devices` (default all local ones),
    or with `client` (a `dask.distributed.Client`) as a task on a worker. Each block is
    written into `out_dir/results.zarr` and marked done; a rerun skips the done blocks, so a
    killed sweep resumes. `shard = (I, N)` runs the blocks `k` with `k % N == I`. Float64
    must be on.
    """
    prepared = prepare(spec_path, overrides)
    remember(spec_path, overrides, prepared)
    spec_text = Path(spec_path).read_text()
    out_dir = Path(out_dir)
    _check_holds(out_dir, prepared.digest)
    every = tasks(prepared, spec_path, overrides, out_dir)
    index, count = shard
    mine = [t for t in every if t.number % count == index]
    laid_out = _store.store_path(out_dir).exists()
    phases.enter("writing", "the store's layout", shown=False)
    store_layout = None if laid_out else layout(prepared, spec_text, overrides)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        if count == 1:
            # Other shards may be writing here from hosts whose processes this one cannot see.
            remove_temporaries(out_dir)
            remove_temporaries(out_dir / _store.MARKERS)
        if store_layout is not None:
            _store.create(out_dir, store_layout)
            _check_holds(out_dir, prepared.digest)  # another shard's, if it was first
        if not (out_dir / "sweep.json").exists():
            write_text(out_dir / "sweep.json", json.dumps(_manifest(prepared, len(every))) + "\n")
        finished = _store.done(out_dir)
        todo = [t for t in mine if t.number not in finished]
        where = f", on {client.dashboard_link}" if client is not None else ""
        variants = sum(len(p.grid.values) for p in prepared.plans.values())
        echo(
            f"sweep {prepared.spec.name}: {variants} variants in {len(every)} chunks "
            f"({len(mine) - len(todo)} of this shard's {len(mine)} already done){where}"
        )
        progress = Progress(len(every), [_variants(prepared, t) for t in todo], echo)
        recorded = phases.active()
        if recorded is not None:  # within a single chunk, say as each device finishes
            recorded.notes = len(todo) == 1
        if client is None:
            for task in todo:
                progress.done(run_task(task, devices))
        else:
            from ._dask import run_tasks_on

            run_tasks_on(client, todo, progress.done)
        return finish(out_dir, echo)
    except KeyboardInterrupt:
        kept = len(_store.done(out_dir))
        raise Interrupted(
            f"{kept} of {len(every)} chunks kept in {out_dir}; rerun to resume"
        ) from None


def _variants(prepared: Prepared, task: BlockTask) -> int:
    return len(prepared.plans[task.base].grid.rows(task.block))


class Progress:
    """The line printed per finished block: which, its variants, the rate so far and the
    time left (from the variants still to run)."""

    def __init__(self, blocks: int, sizes: list[int], echo):
        self.blocks, self.left, self.echo = blocks, sum(sizes), echo
        self.began, self.variants = time.perf_counter(), 0

    def done(self, summary: dict) -> None:
        self.variants += summary["variants"]
        self.left -= summary["variants"]
        rate = self.variants / (time.perf_counter() - self.began)
        self.echo(
            f"  chunk {summary['number'] + 1}/{self.blocks}: {summary['variants']} variants, "
            f"{rate:.2f} variants/s, ETA {max(self.left, 0) / rate:.0f} s"
        )


def finish(out_dir: Path, echo=print):
    """The results of `out_dir` once every block is done, with their summary statistics
    added to the store's attributes; None (after one line saying so) while some are not."""
    phases.enter("writing", "the results")
    attrs = _store.read_attributes(out_dir)
    total = int(attrs["num_blocks"])
    finished = len(_store.done(out_dir))
    if finished < total:
        echo(f"{finished} of {total} chunks done; the results are complete once every shard has")
        return None
    dataset = _store.open_results(out_dir)
    if "summary" not in attrs:
        summary = json.dumps(summarise(dataset))
        _store.update_attributes(out_dir, {"summary": summary})
        dataset.attrs["summary"] = summary
    echo(f"wrote {_store.store_path(out_dir)}")
    return dataset


def merge(sources, out_dir, *, echo=print):
    """Combine the stores of one sweep's shard directories `sources` into `out_dir` (which may
    be one of them): every block done in a source and not in `out_dir` is copied with its
    marker. Returns the results once every block is done, else None. Directories of
    different sweeps, or whose `sweep.json` or store is missing or damaged, are refused
    (`SpecError`, one line) before anything is written."""
    import xarray as xr

    out_dir = Path(out_dir)
    manifests = [read_manifest(s) for s in sources]
    if len({m["fingerprint"] for m in manifests}) != 1:
        raise SpecError("the directories hold different sweeps (their fingerprints differ)")
    digest = manifests[0]["fingerprint"]
    for source in sources:
        if _store.read_attributes(source).get("fingerprint") != digest:
            raise SpecError(f"{source}: its store holds another sweep than its sweep.json")
    if (out_dir / "sweep.json").exists() or _store.store_path(out_dir).exists():
        try:
            _check_holds(out_dir, digest)
        except SpecError:
            raise SpecError(
                f"{out_dir} holds another sweep (its fingerprint differs); "
                "use another --out or remove it"
            ) from None
    for source in sources:  # every chunk decodes, before anything is written
        _store.open_results(source)
    out_dir.mkdir(parents=True, exist_ok=True)
    if not _store.store_path(out_dir).exists():
        with xr.open_zarr(_store.store_path(sources[0]), consolidated=False) as first:
            _store.create(out_dir, _empty_like(first))
    have = _store.done(out_dir)
    for source in sources:
        if Path(source).resolve() == out_dir.resolve():
            continue
        markers = {k: v for k, v in _store.done(source).items() if k not in have}
        if not markers:
            continue
        with xr.open_zarr(_store.store_path(source), consolidated=False) as stored:
            for number, record in markers.items():
                region = {d: slice(*bounds) for d, bounds in record["region"].items()}
                block = stored.isel(region)
                block = block[[n for n in block.data_vars if _within(stored[n].dims, region)]]
                _store.write_block(out_dir, block.load(), region, record)
                have[number] = record
    if not (out_dir / "sweep.json").exists():
        write_text(out_dir / "sweep.json", json.dumps(manifests[0]) + "\n")
    return finish(out_dir, echo)


def _within(dims, region) -> bool:
    """Whether a variable on `dims` is written block by block (it spans the region's dims)."""
    return set(region) <= set(dims)


def _empty_like(stored):
    """A store's layout (`_store.template`) from an opened store: the same variables,
    chunks, coordinates and attributes, nothing written."""
    import dask.array as da
    import xarray as xr

    data = {}
    for name, variable in stored.data_vars.items():
        chunks = variable.encoding.get("chunks", variable.shape)
        if not _within(variable.dims, {d: None for d in _grid_dims(stored)}):
            data[name] = variable.load()
            continue
        values = da.full(
            variable.shape,
            _store.fill_value(variable.dtype),
            dtype=_store.stored_dtype(variable.dtype),
            chunks=chunks,
        )
        data[name] = (variable.dims, values, dict(variable.attrs))
    coords = {k: v.load() for k, v in stored.coords.items()}
    return xr.Dataset(data, coords=coords, attrs=dict(stored.attrs))


def _grid_dims(stored) -> list[str]:
    return list(stored["status"].dims)


def export(source, path) -> Path:
    """Write the finished results of the sweep directory (or store) `source` to the netCDF
    file `path`, atomically; `SpecError` (one line) where the sweep is not finished."""
    source = Path(source)
    if source.name == _store.STORE:
        source = source.parent
    attrs = _store.read_attributes(source)
    total, finished = int(attrs.get("num_blocks", -1)), len(_store.done(source))
    if finished < total:
        raise SpecError(
            f"{source}: {finished} of {total} chunks done; export once the sweep has finished"
        )
    dataset = _store.open_results(source)
    with atomic_file(Path(path)) as tmp:
        dataset.to_netcdf(tmp, engine="h5netcdf")
    return Path(path)
