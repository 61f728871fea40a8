"""Sweeps from a spec on disk: chunk files written atomically, resumable, sharded, merged."""

import json
import time
from pathlib import Path

import jax
import numpy as np

from .._atomic import Interrupted, atomic_file, atomic_files, remove_temporaries, write_text
from .._axes import variants
from .._provenance import provenance
from ._spec import SpecError, expand, fingerprint, read_spec, spec_axes
from ._sweep import SCALAR_METRICS, STATUS, _invalid_reason, sweep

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


def _write_dataset(dataset, path: Path) -> None:
    with atomic_file(path) as tmp:
        dataset.to_netcdf(tmp, engine="h5netcdf")


def _check_variants(spec, studies, tables, axes) -> None:
    """What `sweep` would refuse in a chunk, checked for every base before anything is written:
    `decimate` must divide the output steps, and some variant must pass the checks of the
    Modules its values set (`_sweep._invalid_reason`; the invalid ones are flagged, not run)."""
    for label, study in studies.items():
        sim = study.sim
        steps = round((sim.t1 - sim.t0) / sim.output_dt)
        decimate = spec.output.decimate
        if spec.output.trajectories and steps % decimate:
            raise SpecError(
                f"base {label!r}: output.decimate: must divide the {steps} output steps "
                f"(sim.output_dt = {sim.output_dt:g}), got {decimate}"
            )
        _, paths, _ = variants(study.loop, axes)
        first = ""
        for row in tables[label]:
            reason = _invalid_reason(study.loop, paths, row)
            if not reason:
                break
            first = first or reason
        else:
            raise SpecError(f"base {label!r}: every variant is invalid, e.g. {first}")


def run_sweep(spec_path, out_dir, *, overrides=(), shard=(0, 1), devices=None, echo=print):
    """Run (or resume) the sweep a spec file describes; returns the merged `xarray.Dataset`
    once every chunk is done (None while other shards are missing).

    Each base config is one group of variants (the same axes and samples), run by `sweep` in
    chunks of `spec.chunk_size`, split over `devices` (default all local devices). Each
    finished chunk is written atomically to `out_dir/chunks/`; a rerun skips them, so a killed
    sweep resumes. `shard = (I, N)` runs chunks `k` with `k % N == I` (independent processes
    or hosts); `merge` then combines their directories. Float64 must be on.
    """
    spec, studies = read_spec(spec_path, list(overrides))
    tables = expand(spec, studies)
    axes = spec_axes(spec)
    _check_variants(spec, studies, tables, axes)
    digest = fingerprint(spec, studies)
    out_dir = Path(out_dir)
    resumed = (out_dir / "sweep.json").exists()
    if resumed and read_manifest(out_dir)["fingerprint"] != digest:
        raise SpecError(
            f"{out_dir} holds a sweep from a different spec or base config; "
            "use another --out or remove it"
        )
    chunk_dir = out_dir / "chunks"
    plan, offset = [], 0
    for label, table in tables.items():
        for start in range(0, len(table), spec.chunk_size):
            plan.append((label, offset, slice(start, min(start + spec.chunk_size, len(table)))))
        offset += len(table)
    index, count = shard
    mine = [k for k in range(len(plan)) if k % count == index]
    devices = jax.local_devices() if devices is None else devices
    try:
        if not resumed:
            grid = [a.name or a.path for a in spec.axis]
            params = spec.monte_carlo.param if spec.monte_carlo else []
            out_dir.mkdir(parents=True, exist_ok=True)
            summary = {
                "fingerprint": digest,
                "name": spec.name,
                "variants": offset,
                "grid_axes": grid,
                "random_axes": [p.name or p.path for p in params],
                "bases": list(studies),
            }
            write_text(out_dir / "sweep.json", json.dumps(summary) + "\n")
        chunk_dir.mkdir(parents=True, exist_ok=True)
        remove_temporaries(out_dir)
        remove_temporaries(chunk_dir)
        return _run_chunks(spec, studies, axes, plan, mine, out_dir, devices, echo)
    except KeyboardInterrupt:
        kept = sum((chunk_dir / f"chunk_{k:05d}.nc").exists() for k in range(len(plan)))
        raise Interrupted(
            f"{kept} of {len(plan)} chunks kept in {out_dir}; rerun to resume"
        ) from None


def _run_chunks(spec, studies, axes, plan, mine, out_dir, devices, echo):
    """Run this shard's chunks that are not on disk yet, then merge what is there."""
    chunk_dir = out_dir / "chunks"
    todo = [k for k in mine if not (chunk_dir / f"chunk_{k:05d}.nc").exists()]
    offset = sum(rows.stop - rows.start for _, _, rows in plan)
    echo(
        f"sweep {spec.name}: {offset} variants in {len(plan)} chunks "
        f"({len(mine) - len(todo)} of this shard's {len(mine)} already done), "
        f"{len(devices)} device(s)"
    )
    began, done = time.perf_counter(), 0
    for n, k in enumerate(todo):
        label, first, rows = plan[k]
        study = studies[label]
        try:
            part = sweep(
                study.loop,
                axes,
                sim=study.sim,
                metrics=study.metrics,
                chunk_size=spec.chunk_size,
                stepping=spec.stepping,
                sensitivities=spec.output.sensitivities,
                trajectories=spec.output.trajectories,
                decimate=spec.output.decimate,
                devices=devices,
                subset=rows,
            )
        except ValueError as error:
            raise SpecError(f"base {label!r}: {str(error).splitlines()[0]}") from None
        size = part.sizes["variant"]
        part = part.assign_coords(
            variant=part["variant"].values + first,
            base=("variant", np.array([label] * size, dtype=object)),
        )
        _write_dataset(part, chunk_dir / f"chunk_{k:05d}.nc")
        done += size
        rate = done / (time.perf_counter() - began)
        remaining = sum(plan[j][2].stop - plan[j][2].start for j in todo[n + 1 :])
        echo(
            f"  chunk {k + 1}/{len(plan)}: {size} variants, {rate:.2f} variants/s, "
            f"ETA {remaining / rate:.0f} s"
        )
    return merge([out_dir], out_dir, echo=echo)


def merge(sources, out_dir, *, echo=print):
    """Combine the chunk files of one or more (shard) directories into `results.nc`; returns
    the merged dataset, or None while variants are missing.

    `out_dir/results.nc` and `out_dir/sweep.json` are replaced together, atomically; an
    `out_dir` that holds another sweep is refused (`SpecError`), as are sources whose
    `sweep.json` is missing or damaged (`read_manifest`)."""
    import xarray as xr

    out_dir = Path(out_dir)
    manifests = [read_manifest(s) for s in sources]
    if len({m["fingerprint"] for m in manifests}) != 1:
        raise SpecError("the directories hold different sweeps (their fingerprints differ)")
    if (out_dir / "sweep.json").exists():
        if read_manifest(out_dir)["fingerprint"] != manifests[0]["fingerprint"]:
            raise SpecError(
                f"{out_dir} holds another sweep (its fingerprint differs); "
                "use another --out or remove it"
            )
    files = {}
    for source in sources:
        for path in sorted((Path(source) / "chunks").glob("chunk_*.nc")):
            files[path.name] = path
    total = manifests[0]["variants"]
    datasets = [_load_chunk(xr, p) for p in files.values()]
    have = sum(d.sizes["variant"] for d in datasets)
    if have < total:
        echo(f"{have} of {total} variants done; merge when every shard has finished")
        return None
    merged = xr.concat(
        datasets, dim="variant", data_vars="all", coords="different", compat="equals", join="outer"
    ).sortby("variant")
    merged.attrs.update(
        {
            "title": manifests[0]["name"],
            "source": "robust-adp sweep",
            "fingerprint": manifests[0]["fingerprint"],
            "summary": json.dumps(summarise(merged)),
            "grid_axes": json.dumps(manifests[0]["grid_axes"]),
            "random_axes": json.dumps(manifests[0]["random_axes"]),
            "provenance": json.dumps(provenance()),
        }
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    with atomic_files() as stage:
        merged.to_netcdf(stage(out_dir / "results.nc"), engine="h5netcdf")
        stage(out_dir / "sweep.json").write_text(json.dumps(manifests[0]) + "\n")
    echo(f"wrote {out_dir / 'results.nc'}")
    return merged


def _load_chunk(xr, path: Path):
    """A chunk file, or a one-line `SpecError` for one that is damaged or not a chunk."""
    try:
        dataset = xr.load_dataset(path, engine="h5netcdf")
    except (OSError, ValueError) as error:
        raise SpecError(
            f"{path}: not a readable sweep chunk ({error}); remove it and rerun the sweep"
        ) from None
    if "variant" not in dataset.sizes or "status" not in dataset:
        raise SpecError(
            f"{path}: not a sweep chunk (no variant or status); remove it and rerun the sweep"
        )
    return dataset


def _bases(dataset) -> np.ndarray:
    if "base" in dataset.coords:
        return dataset["base"].values.astype(str)
    return np.full(dataset.sizes["variant"], "base")


def summarise(dataset) -> dict:
    """Counts per status, and per base statistics of each metric over the `ok` variants."""
    status = dataset["status"].values.astype(str)
    base = _bases(dataset)
    out = {"status": {s: int(np.sum(status == s)) for s in STATUS if np.any(status == s)}}
    for label in dict.fromkeys(base):
        stats = {}
        for key in SCALAR_METRICS:
            if key in dataset:
                values = dataset[key].values[(base == label) & (status == "ok")]
                values = values[np.isfinite(values)]
                if values.size:
                    stats[key] = {
                        "mean": float(values.mean()),
                        "std": float(values.std()),
                        "min": float(values.min()),
                        "max": float(values.max()),
                    }
        out[label] = stats
    labels = list(dict.fromkeys(base))
    if len(labels) == 2:
        out["paired"] = paired_comparison(dataset, *labels)
    return out


def paired_comparison(dataset, first: str, second: str) -> dict:
    """Fraction of paired variants (same swept values) where `second` has the smaller metric,
    over the pairs where both are `ok`."""
    base = _bases(dataset)
    a = dataset.isel(variant=np.flatnonzero(base == first))
    b = dataset.isel(variant=np.flatnonzero(base == second))
    if a.sizes["variant"] != b.sizes["variant"]:
        return {}
    both = (a["status"].values.astype(str) == "ok") & (b["status"].values.astype(str) == "ok")
    out = {"pairs": int(both.sum()), "first": first, "second": second}
    for key in SCALAR_METRICS:
        if key in dataset:
            wins = b[key].values[both] < a[key].values[both]
            out[f"fraction_{second}_lower_{key}"] = float(wins.mean()) if both.any() else None
    return out
