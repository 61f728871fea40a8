"""Running a sweep: vmapped, sharded chunks, written atomically, resumable."""

import json
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import xarray as xr

from .. import metrics
from .._lockstep import simulate_lockstep
from .._simulate import simulate
from ..config import ConfigError, build_loop, build_settings, ideal_weights, validate
from ._directions import affine_directions
from ._spec import SpecError, _axis_paths, axis_names, expand, fingerprint, read_spec

STATUS = ("ok", "non_finite", "step_limit", "failed", "invalid")


def _status_code(traj) -> jax.Array:
    finite = traj.final_finite
    ok = traj.result == dfx.RESULTS.successful
    step_limit = traj.result == dfx.RESULTS.max_steps_reached
    return jnp.where(ok & finite, 0, jnp.where(ok | ~finite, 1, jnp.where(step_limit, 2, 3)))


def _scalar_metrics(traj, config_meta):
    components, ideal, settle_fraction, _ = config_meta
    out = metrics.trajectory_metrics(
        traj, components=components, ideal=ideal, settle_fraction=settle_fraction
    )
    return {k: v for k, v in out.items() if k in ("rmse", "energy") or k.endswith("_error")}


def _sensitivities(loop, directions, config_meta, sim_args):
    """d metric / d parameter along each direction (one per swept parameter), forward mode."""
    t0, t1, settings, sample_dt, output_dt = sim_args
    dynamic, static = eqx.partition(loop, eqx.is_array)

    def scalars(dynamic):
        traj = simulate(
            eqx.combine(dynamic, static),
            t1,
            t0=t0,
            settings=settings,
            sample_dt=sample_dt,
            output_dt=t1 - t0,
            adjoint=dfx.ForwardMode(),
        )
        return _scalar_metrics(traj, config_meta)

    return jax.vmap(lambda tangent: jax.jvp(scalars, (dynamic,), (tangent,))[1])(directions)


def _variant_metrics(loop, config_meta, sim_args, directions=None):
    """Simulate one loop and reduce it to its metrics (all arrays, so it vmaps)."""
    t0, t1, settings, sample_dt, output_dt = sim_args
    traj = simulate(loop, t1, t0=t0, settings=settings, sample_dt=sample_dt, output_dt=output_dt)
    out = _trajectory_metrics(traj, config_meta)
    if directions is not None:
        out["sensitivity"] = _sensitivities(loop, directions, config_meta, sim_args)
    return out


def _lockstep_metrics(loops, config_meta, sim_args):
    """`vmap` of `_variant_metrics` (without sensitivities), the batch integrated in lockstep."""
    t0, t1, settings, sample_dt, output_dt = sim_args
    trajs = simulate_lockstep(
        loops, t1, t0=t0, settings=settings, sample_dt=sample_dt, output_dt=output_dt
    )
    return jax.vmap(lambda traj: _trajectory_metrics(traj, config_meta))(trajs)


def _trajectory_metrics(traj, config_meta):
    components, ideal, settle_fraction, keep_states = config_meta
    out = metrics.trajectory_metrics(
        traj, components=components, ideal=ideal, settle_fraction=settle_fraction
    )
    out.update(num_steps=traj.num_steps, num_events=traj.num_events, status=_status_code(traj))
    if keep_states:
        out["trajectory"] = traj.states
    return out


SCALAR_METRICS = (
    "rmse",
    "energy",
    "critic_weight_error",
    "actor_weight_error",
    "observer_convergence_time",
)


class _Group:
    """The variants of one base config: same structure, so one compiled function."""

    def __init__(self, label, variants, spec):
        self.label = label
        self.variants = variants
        first_valid = None
        self.loops, self.invalid = [], []
        for variant in variants:
            try:
                config = validate(variant.raw)
                loop = build_loop(config)
                first_valid = first_valid or (config, loop)
                self.loops.append(loop)
                self.invalid.append(False)
            except ConfigError as error:
                self.loops.append(None)
                self.invalid.append(str(error))
        if first_valid is None:
            raise SpecError(
                f"base {label!r}: every variant is an invalid config, e.g. {self.invalid[0]}"
            )
        self.config, base_loop = first_valid
        self.loops = [base_loop if loop is None else loop for loop in self.loops]
        sim = self.config.sim
        output_dt = (
            sim.output_dt * spec.output.decimate if spec.output.trajectories else sim.t1 - sim.t0
        )
        self.sim_args = (sim.t0, sim.t1, build_settings(sim), sim.sample_dt, output_dt)
        ideal = ideal_weights(self.config)
        components = self.config.metrics.error_components
        self.meta = (
            None if components is None else np.asarray(components),
            None if ideal is None else jnp.asarray(ideal),
            self.config.metrics.settle_fraction,
            spec.output.trajectories,
        )
        self.directions = self._directions(spec) if spec.output.sensitivities else None

    def _directions(self, spec):
        """For each swept parameter, the (constant) change of the loop's array leaves per unit
        change of the config value (checked affine)."""
        index = self.invalid.index(False)
        variant = self.variants[index]
        paths = dict(zip(axis_names(spec), _axis_paths(spec), strict=True))
        try:
            return affine_directions(variant.raw, paths, variant.values)
        except SpecError as error:
            raise SpecError(f"axis {error}") from None


def _batched_runner(meta, sim_args, devices, directions=None, stepping="lockstep"):
    """A function of a stacked batch of loops that splits it over `devices`.

    Each device gets its own contiguous slice, placed on it, and runs one jitted `vmap` over
    it from its own host thread, so the devices run at once and each stops at its own slowest
    variant (measured 2.3x on two CPU devices). A GSPMD-sharded `vmap` instead synchronised
    the devices at every solver step and ran twice as slow on two CPU devices as on one;
    `shard_map` gave 1.8x, and neither it nor `pmap` traces the event root finder of
    covariance resetting.

    `stepping = "lockstep"`: the variants on a device share their steps (`LockstepBatch`),
    unless they have events or sensitivities are asked for; "independent": each variant takes
    its own steps, so its result does not depend on its batch-mates even at the level of the
    solver tolerance.
    """

    t0, t1, settings, sample_dt, output_dt = sim_args
    # Plain forward runs per variant, under vmap: the unrolled Tsit5 is 1.7x faster per step.
    # In lockstep the per-step work is shared and it gains too little for its twice longer
    # compile (`benchmarks/step_cost.py`); so it does under forward-mode sensitivities, whose
    # compile it made the longest of any sweep.
    if directions is None:
        settings = settings.without_reverse_mode()
    independent_args = (t0, t1, settings, sample_dt, output_dt)

    # Loops with events (covariance resets) are vmapped too. Under vmap the lanes' segment
    # loops are tied together and the solver's branches become selects; with `eigvalsh` as the
    # reset condition that made them 2-3x slower than one at a time (`lax.map`). With the
    # written-out condition (`definiteness_margin`), 8 vessel variants: 2.6x faster vmapped
    # with the NDO (no reset fires; 2 s), and 7 % slower without it (7 resets each; 31 s).
    @eqx.filter_jit
    def per_variant(loops):
        one = lambda loop: _variant_metrics(loop, meta, independent_args, directions)  # noqa: E731
        return eqx.filter_vmap(one)(loops)

    lockstep = eqx.filter_jit(lambda loops: _lockstep_metrics(loops, meta, sim_args))

    def run(loops):
        size = jax.tree.leaves(eqx.filter(loops, eqx.is_array))[0].shape[0]
        # One variant gains nothing from lockstep and pays its per-step masking.
        alone = size == 1 or stepping == "independent"
        if alone or loops.has_events or directions is not None:
            return jax.tree.map(np.asarray, per_variant(loops))
        out = jax.tree.map(np.asarray, lockstep(loops))
        if np.all(out["status"] <= STATUS.index("non_finite")):
            return out
        # The common step failed the batch (a variant needing far more steps than the rest,
        # e.g. a stiff or diverging one): integrate each variant on its own, so only the
        # failing ones are flagged.
        return jax.tree.map(np.asarray, per_variant(loops))

    def dispatch(loops):
        dynamic, static = eqx.partition(loops, eqx.is_array)
        size = jax.tree.leaves(dynamic)[0].shape[0]
        per_device = -(-size // len(devices))
        slices = [
            jax.tree.map(lambda x, k=k: x[k * per_device : (k + 1) * per_device], dynamic)
            for k in range(len(devices))
        ]
        work = [
            (piece, device)
            for piece, device in zip(slices, devices, strict=True)
            if jax.tree.leaves(piece)[0].shape[0] > 0
        ]

        def one(item):
            piece, device = item
            return run(eqx.combine(jax.device_put(piece, device), static))

        # One host thread per device: XLA's CPU devices otherwise run one after another.
        with ThreadPoolExecutor(len(work)) as pool:
            pieces = list(pool.map(one, work))
        return jax.tree.map(lambda *xs: np.concatenate(xs), *pieces)

    return dispatch


def _stack(loops):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *loops)


def _chunk_dataset(group, indices, local, results, names, spec):
    """One chunk's results as a Dataset on the global `variant` index."""
    data, coords = {}, {"variant": np.asarray(indices)}
    status = np.asarray(results["status"])[: len(local)]
    invalid = np.array([bool(group.invalid[i]) for i in local])
    status = np.where(invalid, STATUS.index("invalid"), status)
    good = status == 0
    for key in SCALAR_METRICS:
        if key in results:
            values = np.asarray(results[key], dtype=float)[: len(local)]
            data[key] = ("variant", np.where(good, values, np.nan))
    for key in ("num_steps", "num_events"):
        data[key] = ("variant", np.asarray(results[key])[: len(local)])
    for key in ("final_critic_weights", "final_actor_weights"):
        if key in results:
            values = np.asarray(results[key], dtype=float)[: len(local)]
            data[key] = (("variant", "basis"), np.where(good[:, None], values, np.nan))
    if "trajectory" in results:
        for path, leaf in jax.tree_util.tree_flatten_with_path(results["trajectory"])[0]:
            name = "trajectory." + jax.tree_util.keystr(path, simple=True, separator=".")
            value = np.asarray(leaf)[: len(local)]
            dims = ["variant", "time"] + [f"{name}_dim{k}" for k in range(2, value.ndim)]
            data[name] = (dims, value)
        t0, t1, _, _, output_dt = group.sim_args
        coords["time"] = t0 + output_dt * np.arange(int(round((t1 - t0) / output_dt)) + 1)
    if "sensitivity" in results:
        coords["parameter"] = np.array(names, dtype=object)
        for key, value in results["sensitivity"].items():
            value = np.asarray(value, dtype=float)[: len(local)]
            data[f"d_{key}"] = (("variant", "parameter"), np.where(good[:, None], value, np.nan))
    data["status"] = ("variant", np.array([STATUS[c] for c in status], dtype=object))
    data["invalid_reason"] = (
        "variant",
        np.array([group.invalid[i] or "" for i in local], dtype=object),
    )
    coords["base"] = ("variant", np.array([group.label] * len(local), dtype=object))
    for name in names:
        coords[name] = ("variant", np.array([group.variants[i].values[name] for i in local]))
    return xr.Dataset(data, coords=coords)


def _write_atomic(dataset: xr.Dataset, path: Path) -> None:
    tmp = path.with_suffix(".nc.partial")
    dataset.to_netcdf(tmp, engine="h5netcdf")
    tmp.replace(path)


def run_sweep(
    spec_path,
    out_dir,
    *,
    overrides=(),
    shard=(0, 1),
    devices=None,
    echo=print,
) -> xr.Dataset | None:
    """Run (or resume) a sweep; returns the merged dataset once every chunk is done.

    Chunks of `spec.chunk_size` variants run as one `vmap`, split over `devices` (default all
    local devices). Each finished chunk is written atomically to `out_dir/chunks/`; a rerun
    skips them, so a killed sweep resumes. `shard = (I, N)` runs chunks `k` with `k % N == I`
    (independent processes or hosts); `merge` then combines their directories.
    """
    spec, raws = read_spec(spec_path, list(overrides))
    variants = expand(spec, raws)
    names = axis_names(spec)
    digest = fingerprint(spec, raws)
    out_dir = Path(out_dir)
    chunk_dir = out_dir / "chunks"
    chunk_dir.mkdir(parents=True, exist_ok=True)
    manifest = out_dir / "sweep.json"
    if manifest.exists():
        previous = json.loads(manifest.read_text())
        if previous.get("fingerprint") != digest:
            raise SpecError(
                f"{out_dir} holds a sweep from a different spec or base config; "
                "use another --out or remove it"
            )
    else:
        grid = [a.name or a.path for a in spec.axis]
        manifest.write_text(
            json.dumps(
                {
                    "fingerprint": digest,
                    "name": spec.name,
                    "variants": len(variants),
                    "grid_axes": grid,
                    "random_axes": [n for n in names if n not in grid],
                    "bases": list(raws),
                }
            )
            + "\n"
        )
    plan = []
    start = 0
    labels = list(raws)
    for label in labels:
        members = [v for v in variants if v.base == label]
        group = _Group(label, members, spec)
        for offset in range(0, len(members), spec.chunk_size):
            local = list(range(offset, min(offset + spec.chunk_size, len(members))))
            plan.append((group, [start + i for i in local], local))
        start += len(members)
    index, count = shard
    mine = [k for k in range(len(plan)) if k % count == index]
    todo = [k for k in mine if not (chunk_dir / f"chunk_{k:05d}.nc").exists()]
    devices = jax.local_devices() if devices is None else devices
    echo(
        f"sweep {spec.name}: {len(variants)} variants in {len(plan)} chunks "
        f"({len(mine) - len(todo)} of this shard's {len(mine)} already done), "
        f"{len(devices)} device(s)"
    )
    runners = {}
    began, done_variants = time.perf_counter(), 0
    for n, k in enumerate(todo):
        group, indices, local = plan[k]
        if group.label not in runners:
            runners[group.label] = _batched_runner(
                group.meta, group.sim_args, devices, group.directions, spec.stepping
            )
        size = -(-spec.chunk_size // len(devices)) * len(devices)
        chunk = [group.loops[i] for i in local]
        chunk += [chunk[0]] * (size - len(chunk))
        results = jax.block_until_ready(runners[group.label](_stack(chunk)))
        _write_atomic(
            _chunk_dataset(group, indices, local, results, names, spec),
            chunk_dir / f"chunk_{k:05d}.nc",
        )
        done_variants += len(local)
        elapsed = time.perf_counter() - began
        rate = done_variants / elapsed
        remaining = sum(len(plan[j][2]) for j in todo[n + 1 :])
        echo(
            f"  chunk {k + 1}/{len(plan)}: {len(local)} variants, {rate:.2f} variants/s, "
            f"ETA {remaining / rate:.0f} s"
        )
    return merge([out_dir], out_dir, echo=echo, expected=len(plan), spec=spec)


def merge(sources, out_dir, *, echo=print, expected=None, spec=None) -> xr.Dataset | None:
    """Combine the chunk files of one or more (shard) directories into `results.nc`."""
    out_dir = Path(out_dir)
    manifests = [json.loads((Path(s) / "sweep.json").read_text()) for s in sources]
    if len({m["fingerprint"] for m in manifests}) != 1:
        raise SpecError("the directories hold different sweeps (their fingerprints differ)")
    files = {}
    for source in sources:
        for path in sorted((Path(source) / "chunks").glob("chunk_*.nc")):
            files[path.name] = path
    total = manifests[0]["variants"]
    datasets = [xr.load_dataset(p, engine="h5netcdf") for p in files.values()]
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
        }
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "sweep.json").write_text(json.dumps(manifests[0]) + "\n")
    _write_atomic(merged, out_dir / "results.nc")
    echo(f"wrote {out_dir / 'results.nc'}")
    return merged


def summarise(dataset: xr.Dataset) -> dict:
    """Counts per status and statistics of each metric over the `ok` variants only."""
    status = dataset["status"].values.astype(str)
    out = {"status": {s: int(np.sum(status == s)) for s in STATUS if np.any(status == s)}}
    for base in np.unique(dataset["base"].values.astype(str)):
        select = (dataset["base"].values.astype(str) == base) & (status == "ok")
        stats = {}
        for key in SCALAR_METRICS:
            if key in dataset:
                values = dataset[key].values[select]
                values = values[np.isfinite(values)]
                if values.size:
                    stats[key] = {
                        "mean": float(values.mean()),
                        "std": float(values.std()),
                        "min": float(values.min()),
                        "max": float(values.max()),
                    }
        out[base] = stats
    bases = list(np.unique(dataset["base"].values.astype(str)))
    if len(bases) == 2:
        out["paired"] = paired_comparison(dataset, *bases)
    return out


def paired_comparison(dataset: xr.Dataset, first: str, second: str) -> dict:
    """Fraction of paired variants (same swept values) where `second` has the smaller metric,
    over the pairs where both are `ok`."""
    base = dataset["base"].values.astype(str)
    a, b = (
        dataset.isel(variant=np.flatnonzero(base == first)),
        dataset.isel(variant=np.flatnonzero(base == second)),
    )
    if a.sizes["variant"] != b.sizes["variant"]:
        return {}
    both = (a["status"].values.astype(str) == "ok") & (b["status"].values.astype(str) == "ok")
    out = {"pairs": int(both.sum()), "first": first, "second": second}
    for key in SCALAR_METRICS:
        if key in dataset:
            wins = b[key].values[both] < a[key].values[both]
            out[f"fraction_{second}_lower_{key}"] = float(wins.mean()) if both.any() else None
    return out
