"""Sweeps from a spec on disk: one zarr store filled block by block, resumable, sharded,
merged and exported.

The driver reads and checks the spec, lays out `OUT/results.zarr` (`_store`), and runs the
`BlockTask`s that have no marker yet: in this process one after another, or as Dask tasks
(`_dask`). A rerun skips the blocks whose markers exist, so a killed sweep resumes; shards
(`--shard I/N`) run the blocks whose number is `I` modulo `N`, into one shared directory or
into their own, which `merge` combines.
"""

import contextlib
import json
import os
import time
from pathlib import Path

import numpy as np

from ... import phases
from ...sweep import placeholder_results
from .._atomic import (
    Interrupted,
    atomic_file,
    foreign_entry,
    remove_temporaries,
    write_failure,
    write_netcdf,
    write_text,
)
from . import _store
from ._labelled import block_dataset, results_layout, sweep_attributes
from ._metadata import apply_attributes
from ._results import grid_coordinates
from ._spec import SpecError
from ._summary import paired_comparison, summarise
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
        attributes = results_layout(first).attributes["ideal_weights"]
        if prepared.labelled and not all(np.array_equal(ideal[0], w) for w in ideal):
            dataset["ideal_weights"] = (("base", "weight"), np.stack(ideal), attributes)
        else:
            dataset["ideal_weights"] = ("weight", ideal[0], attributes)
    coordinates = dataset.drop_vars(list(dataset.data_vars))
    apply_attributes(coordinates, results_layout(first).attributes)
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


# What a sweep directory holds: its manifest, its store (any files), its markers, the figures
# `robust-adp plot` writes beside the results, and exports of them; a directory holding
# anything else (a run's config.toml, say) is another kind of output, not written into.
SWEEP_FILES = ("sweep.json", "*.nc", "*.png", "*.pdf", "*.svg")
SWEEP_DIRECTORIES = {_store.STORE: None, _store.MARKERS: ("block_*.json",)}


def replace_problem(out_dir: Path) -> str | None:
    """Why `out_dir` is not a directory to write a sweep into (None if it is: absent, empty,
    or holding only what a sweep writes)."""
    entry = foreign_entry(out_dir, SWEEP_FILES, SWEEP_DIRECTORIES)
    if entry is None:
        return None
    return f"holds {entry}, which is not part of a sweep directory; use another --out or remove it"


def expected_grid(prepared: Prepared) -> _store.BlockGrid:
    """The blocks of the store that `layout` lays out for `prepared` (`_store.BlockGrid`)."""
    grid = next(iter(prepared.plans.values())).grid
    if not prepared.labelled:
        return _store.BlockGrid(grid.names, grid.shape, grid.block)
    bases = len(prepared.plans)
    return _store.BlockGrid(("base", *grid.names), (bases, *grid.shape), (1, *grid.block))


def _check_layout(out_dir: Path, grid: _store.BlockGrid) -> None:
    """Refuse a store in `out_dir` whose blocks (its attributes and its variables' shapes and
    chunks, checked) or metadata (every variable's codecs) are not those of `grid`."""
    found = _store.block_grid(out_dir)
    if found != grid:
        raise SpecError(
            f"{_store.store_path(out_dir)}: laid out as {found.describe()}, not as this "
            f"sweep's {grid.describe()}; use another --out or remove it"
        )
    with _store.open_store(out_dir):
        pass


def _kept(out_dir: Path, grid: _store.BlockGrid) -> str:
    """What a sweep or merge into `out_dir` that stops now keeps there."""
    done = len(_store.done(out_dir, grid)) if _store.store_path(out_dir).exists() else 0
    return f"{done} of {grid.num_blocks} chunks kept in {out_dir}; rerun to resume"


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
    out_dir = Path(out_dir)
    problem = replace_problem(out_dir)
    if problem is not None:
        raise SpecError(f"{out_dir}: {problem}")
    prepared = prepare(spec_path, overrides, echo=echo)
    remember(spec_path, overrides, prepared)
    spec_text = Path(spec_path).read_text()
    _check_holds(out_dir, prepared.digest)
    grid = expected_grid(prepared)
    every = tasks(prepared, spec_path, overrides, out_dir)
    index, count = shard
    mine = [t for t in every if t.number % count == index]
    laid_out = _store.store_path(out_dir).exists()
    if laid_out:
        _check_layout(out_dir, grid)  # before anything is written
    phases.enter("writing", "the store's layout", shown=False)
    store_layout = None if laid_out else layout(prepared, spec_text, overrides)
    created = not out_dir.exists()
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        if count == 1:
            # Other shards may be writing here from hosts whose processes this one cannot see.
            remove_temporaries(out_dir)
            remove_temporaries(out_dir / _store.MARKERS)
        if store_layout is not None:
            _store.create(out_dir, store_layout)
            _check_holds(out_dir, prepared.digest)  # another shard's, if it was first
            _check_layout(out_dir, grid)
        if not (out_dir / "sweep.json").exists():
            write_text(out_dir / "sweep.json", json.dumps(_manifest(prepared, len(every))) + "\n")
        finished = _store.done(out_dir, grid)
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
        raise Interrupted(_kept(out_dir, grid)) from None
    except OSError as error:
        failure = write_failure(error, out_dir)
        if failure is None:
            raise
        if created and not _store.store_path(out_dir).exists():
            with contextlib.suppress(OSError):
                out_dir.rmdir()  # this sweep made it, and wrote nothing in it
            raise failure.keeping(f"{out_dir} unchanged") from None
        raise failure.keeping(_kept(out_dir, grid)) from None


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
    added to the store's attributes and its metadata consolidated (`_store.consolidate`);
    None (after one line saying so) while some are not."""
    phases.enter("writing", "the results")
    attrs = _store.read_attributes(out_dir)
    grid = _store.block_grid(out_dir)
    total, finished = grid.num_blocks, len(_store.done(out_dir, grid))
    if finished < total:
        echo(f"{finished} of {total} chunks done; the results are complete once every shard has")
        return None
    dataset = _store.open_results(out_dir)
    if "summary" not in attrs:
        summary = json.dumps(summarise(dataset))
        _store.update_attributes(out_dir, {"summary": summary})
        dataset.attrs["summary"] = summary
    _store.consolidate(out_dir)
    echo(f"wrote {_store.store_path(out_dir)}")
    return dataset


def merge(sources, out_dir, *, echo=print):
    """Combine the stores of one sweep's shard directories `sources` into `out_dir` (which may
    be one of them): every block done in a source and not in `out_dir` is copied with its
    marker. Returns the results once every block is done, else None. Directories of
    different sweeps, whose `sweep.json` or store is missing or damaged, whose stores are laid
    out differently, or whose marker files do not all mark blocks of their store's grid, are
    refused (`SpecError`, one line) before anything is written; so is an `out_dir` that holds
    another sweep or another kind of output. A block is copied over the region its number
    gives in the grid, never one its marker names."""
    out_dir = Path(out_dir)
    problem = replace_problem(out_dir)
    if problem is not None:
        raise SpecError(f"{out_dir}: {problem}")
    manifests = [read_manifest(s) for s in sources]
    if len({m["fingerprint"] for m in manifests}) != 1:
        raise SpecError("the directories hold different sweeps (their fingerprints differ)")
    digest = manifests[0]["fingerprint"]
    grids = []
    for source in sources:
        if _store.read_attributes(source).get("fingerprint") != digest:
            raise SpecError(f"{source}: its store holds another sweep than its sweep.json")
        grid = _store.block_grid(source)
        for path, number in _store.marker_files(source).items():
            try:
                _store.read_marker(path, number, grid)
            except ValueError as error:
                raise SpecError(
                    f"{path}: not a marker of a block of {_store.store_path(source)} ({error})"
                ) from None
        grids.append(grid)
    if any(grid != grids[0] for grid in grids):
        raise SpecError("the directories' stores are laid out in different blocks")
    grid = grids[0]
    if (out_dir / "sweep.json").exists() or _store.store_path(out_dir).exists():
        try:
            _check_holds(out_dir, digest)
        except SpecError:
            raise SpecError(
                f"{out_dir} holds another sweep (its fingerprint differs); "
                "use another --out or remove it"
            ) from None
    if _store.store_path(out_dir).exists():
        _check_layout(out_dir, grid)
    for source in sources:  # every chunk decodes, before anything is written
        _store.open_results(source)
    created = not out_dir.exists()
    try:
        return _copy_blocks(sources, out_dir, grid, manifests[0], echo)
    except OSError as error:
        failure = write_failure(error, out_dir)
        if failure is None:
            raise
        if created and not _store.store_path(out_dir).exists():
            with contextlib.suppress(OSError):
                out_dir.rmdir()
            raise failure.keeping(f"{out_dir} unchanged") from None
        kept = _kept(out_dir, grid).replace("rerun to resume", "rerun the merge")
        raise failure.keeping(kept) from None


def _copy_blocks(sources, out_dir: Path, grid: _store.BlockGrid, manifest: dict, echo):
    """`merge`'s writing, once everything is checked."""
    out_dir.mkdir(parents=True, exist_ok=True)
    if not _store.store_path(out_dir).exists():
        with _store.open_store(sources[0]) as first:
            _store.create(out_dir, _empty_like(first))
    have = _store.done(out_dir, grid)
    for source in sources:
        if Path(source).resolve() == out_dir.resolve():
            continue
        markers = {k: v for k, v in _store.done(source, grid).items() if k not in have}
        if not markers:
            continue
        with _store.open_store(source) as stored:
            for number, record in markers.items():
                region = grid.region(number)
                block = stored.isel(region)
                block = block[[n for n in block.data_vars if _within(stored[n].dims, region)]]
                _store.write_block(out_dir, block.load(), region, record)
                have[number] = record
    if not (out_dir / "sweep.json").exists():
        write_text(out_dir / "sweep.json", json.dumps(manifest) + "\n")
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


def export_problem(path: Path) -> str | None:
    """Why `export` would not write `path` (None if it would: absent, or a netCDF export of a
    sweep, which it replaces)."""
    path = Path(path)
    if not os.path.lexists(path):
        return None
    if path.is_dir():
        return "is a directory"
    if not path.is_file():
        return "is not a regular file"
    try:
        import h5netcdf

        with h5netcdf.File(path, "r") as file:
            ours = {"fingerprint", "sweep_spec", "num_blocks"} <= set(file.attrs)
    except Exception:  # whatever h5py raises for a file that is not HDF5
        ours = False
    if not ours:
        return "exists and is not a sweep's netCDF export; use another path or remove it"
    return None


def export(source, path) -> Path:
    """Write the finished results of the sweep directory (or store) `source` to the netCDF
    file `path`, atomically, replacing an earlier export there (`export_problem`: anything
    else is refused); `SpecError` (one line) where the sweep is not finished or its store's
    attributes or markers do not describe a whole grid of blocks."""
    source, path = Path(source), Path(path)
    if source.name == _store.STORE:
        source = source.parent
    problem = export_problem(path)
    if problem is not None:
        raise SpecError(f"{path}: {problem}")
    grid = _store.block_grid(source)
    finished = len(_store.done(source, grid))
    if finished < grid.num_blocks:
        raise SpecError(
            f"{source}: {finished} of {grid.num_blocks} chunks done; "
            "export once the sweep has finished"
        )
    dataset = _store.open_results(source)
    with atomic_file(path) as tmp:
        write_netcdf(tmp, dataset)
    return path
