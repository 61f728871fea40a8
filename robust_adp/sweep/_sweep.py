"""`sweep`: many variants of one closed loop, run as batched, device-split chunks.

The axes are resolved once into a table of values (variants x parameters). Each chunk of rows
is put into the loop with `LeafPath.set` under `jax.vmap`, so any numeric leaf of any
`AbstractClosedLoop` can be swept, and sensitivities are forward-mode derivatives through the
same `set`: they hold for leaves that enter the loop nonlinearly too.
"""

import dataclasses
import json
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Literal

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._abstract_closed_loop import AbstractClosedLoop
from .._axes import Axis, MonteCarlo, apply, labels, stacked, variants
from .._closed_loop import ClosedLoopState
from .._leaf_path import LeafPath
from .._lockstep import simulate_lockstep
from .._provenance import provenance
from .._simulate import simulate, time_grid
from ..config import MetricSettings, SimulationSettings
from ..metrics import energy, rmse, trajectory_metrics

STATUS = ("ok", "non_finite", "step_limit", "failed", "invalid")
SCALAR_METRICS = (
    "rmse",
    "energy",
    "critic_weight_error",
    "actor_weight_error",
    "observer_convergence_time",
)
# The convergence time is piecewise constant in the parameters: no useful derivative.
_DIFFERENTIABLE = ("rmse", "energy", "critic_weight_error", "actor_weight_error")


def _status_code(traj) -> jax.Array:
    finite = traj.final_finite
    ok = traj.result == dfx.RESULTS.successful
    step_limit = traj.result == dfx.RESULTS.max_steps_reached
    # A solve ended by `DivergenceStop` (no finite trial even at the smallest step) diverged.
    diverged = ~finite | (traj.result == dfx.RESULTS.dt_min_reached)
    return jnp.where(ok & finite, 0, jnp.where(ok | diverged, 1, jnp.where(step_limit, 2, 3)))


def _measure(traj, settings: MetricSettings, keep_states: bool) -> dict:
    """The metrics, step counts and status of one trajectory (all arrays, so it vmaps)."""
    components = settings.error_components
    components = None if components is None else np.asarray(components)
    if isinstance(traj.final_state, ClosedLoopState):
        out = trajectory_metrics(
            traj,
            components=components,
            ideal=settings.ideal_weights,
            settle_fraction=settings.settle_fraction,
        )
    else:
        # Another loop has the samples every loop declares, but no learner or observer state.
        error = traj.tracking_error if components is None else traj.tracking_error[..., components]
        out = {"rmse": rmse(error), "energy": energy(traj.plant_input)}
    out.update(num_steps=traj.num_steps, num_events=traj.num_events, status=_status_code(traj))
    if keep_states:
        out["trajectory"] = traj.states
    return out


def _output_dt(sim: SimulationSettings, decimate: int | None) -> float:
    """The stored states' step: every `decimate` output steps, or only the end."""
    return sim.t1 - sim.t0 if decimate is None else sim.output_dt * decimate


@eqx.filter_jit
def _independent(loop, paths, values, sim, settings, decimate, sensitivities):
    """Each row on its own steps (vmapped solves); with `sensitivities`, also the Jacobian of
    the differentiable metrics with respect to the row (forward mode, one column per value)."""
    # Under vmap the unrolled Tsit5 is 1.7x faster per step; under forward-mode sensitivities
    # it made the longest compile of any sweep, so those keep diffrax's.
    options = (sim if sensitivities else sim.without_reverse_mode()).simulate_options()
    options["output_dt"] = _output_dt(sim, decimate)
    adjoint = dfx.ForwardMode() if sensitivities else dfx.RecursiveCheckpointAdjoint()

    def run(row):
        traj = simulate(apply(loop, paths, row), sim.t1, adjoint=adjoint, **options)
        out = _measure(traj, settings, decimate is not None)
        return {k: out[k] for k in _DIFFERENTIABLE if k in out}, out

    def with_sensitivities(row):
        jacobian, out = jax.jacfwd(run, has_aux=True)(row)
        return {**out, "sensitivity": jacobian}

    return jax.vmap(with_sensitivities if sensitivities else lambda row: run(row)[1])(values)


@eqx.filter_jit
def _lockstep(loop, paths, values, sim, settings, decimate):
    """The rows integrated as one ODE with common steps (`LockstepBatch`)."""
    options = sim.simulate_options() | {"output_dt": _output_dt(sim, decimate)}
    trajs = simulate_lockstep(stacked(loop, paths, values), sim.t1, **options)
    return jax.vmap(lambda traj: _measure(traj, settings, decimate is not None))(trajs)


def _run_piece(loop, paths, values, options) -> dict:
    """One device's rows: in lockstep where that applies, else each on its own steps.

    Lockstep needs no events and no sensitivities, and one row gains nothing from it. A
    lockstep batch is kept only if every row in it is ok; otherwise the whole batch is rerun
    with each row on its own steps. A failing row's lockstep outcome says how the common steps
    went, not how the row fares: one that turns non-finite is dropped from the common steps
    and reported `non_finite` (on its own steps it rejects every step until the step limit),
    and one that needs far more steps than the rest (stiff or diverging) takes the common
    step to the step limit. Before it is dropped or the batch stops, it has also shrunk the
    common steps of its healthy batch-mates, moving their values. Each row's vmapped solve is
    unaffected by its batch-mates (bit for bit on a CPU, for a given number of rows per
    device), so after the rerun every row's status and values are its own.
    """
    sim, settings, decimate, stepping, sensitivities = options

    def independent():
        out = _independent(loop, paths, values, sim, settings, decimate, sensitivities)
        return jax.tree.map(np.asarray, out)

    if len(values) == 1 or stepping == "independent" or loop.has_events or sensitivities:
        return independent()
    out = jax.tree.map(np.asarray, _lockstep(loop, paths, values, sim, settings, decimate))
    if np.all(out["status"] == STATUS.index("ok")):
        return out
    return independent()


def _run_chunk(loop, paths, values, devices, options) -> dict:
    """Split a chunk's rows over `devices`, one contiguous slice and host thread each.

    Each device then stops at its own slowest variant (measured 2.3x on two CPU devices;
    XLA's CPU devices otherwise run one after another). A GSPMD-sharded `vmap` synchronised
    the devices at every solver step and ran twice as slow on two CPU devices as on one;
    `shard_map` gave 1.8x, and neither it nor `pmap` traces the event root finder of
    covariance resetting.
    """
    dynamic, static = eqx.partition(loop, eqx.is_array)

    def one(item):
        piece, device = item
        placed = eqx.combine(jax.device_put(dynamic, device), static)
        return _run_piece(placed, paths, jax.device_put(piece, device), options)

    work = list(zip(np.array_split(values, len(devices)), devices, strict=True))
    with ThreadPoolExecutor(len(work)) as pool:
        pieces = list(pool.map(one, work))
    return jax.tree.map(lambda *xs: np.concatenate(xs), *pieces)


def _invalid_reason(loop, paths: list[LeafPath], row) -> str:
    """Why the variant `row` is refused by the Modules that hold its leaves ("" if not).

    `set` bypasses the constructors, so each Module holding a swept leaf is built again with
    the variant's values (in NumPy: this runs for every variant), which runs its checks. The
    loop's own check (that its components fit) concerns shapes, which `set` keeps.
    """
    owners: dict[tuple[str, ...], list[int]] = {}
    for j, path in enumerate(paths):
        if len(path.attributes) > 1:
            owners.setdefault(path.attributes[:-1], []).append(j)
    for owner, columns in owners.items():
        module = loop
        for name in owner:
            module = getattr(module, name)
        arguments = {f.name: getattr(module, f.name) for f in dataclasses.fields(module) if f.init}
        for j in columns:
            name = paths[j].attributes[-1]
            if not isinstance(arguments[name], np.ndarray):
                arguments[name] = np.array(arguments[name])
            arguments[name][paths[j].index] = row[j]
        try:
            type(module)(**arguments)
        except ValueError as error:
            return ".".join(owner) + "." + str(error).strip().splitlines()[0]
    return ""


def sweep(
    loop: AbstractClosedLoop,
    axes: Sequence[Axis],
    *,
    sim: SimulationSettings,
    metrics: MetricSettings = MetricSettings(),
    chunk_size: int = 256,
    stepping: Literal["lockstep", "independent"] = "lockstep",
    sensitivities: bool = False,
    trajectories: bool = False,
    decimate: int = 10,
    devices: Sequence[jax.Device] | None = None,
    subset: slice | None = None,
):
    """Simulate every variant of `loop` that `axes` describe, and measure each.

    The axes give a table of values (grid factors form a product in the order given, a `Zip`
    counting as one, Monte Carlo samples vary fastest); each variant is `loop` with one row of
    it set (`LeafPath.set`: a scalar into a vector leaf sets every element). Chunks of
    `chunk_size` variants run as one compiled call, split over `devices`; with `stepping =
    "lockstep"` the variants on a device share their steps (each variant's error still
    controlled), with "independent" each takes its own. A variant that fails (step limit,
    non-finite state) is flagged in `status`; one whose values fail the checks of the Module
    they set (a negative gain) is `invalid` and not run.

    A lockstep batch (a device's share of a chunk) in which any variant is not ok is rerun
    with every variant on its own steps. So a variant's status is the one it gets on its own
    steps, whatever its batch-mates, and a failing variant does not move its batch-mates:
    they get the values an `"independent"` sweep gives them, which differ from their lockstep
    values by the solver's error. The rerun lasts until its slowest variant's solve ends, and
    a variant whose trial steps are never finite is rejected step after step until
    `sim.max_steps` (as when it runs alone): a sweep that may hold such variants should set a
    step limit it can afford.

    **Arguments:**

    - `loop`: any `AbstractClosedLoop` (from a config or built in Python).
    - `axes`: `Grid`, `Zip` and at most one `MonteCarlo`, over numeric leaves by dotted path.
    - `sim`: the time window, sampling and solver; `metrics`: what the metrics measure.
    - `sensitivities`: also `d_<metric>` on `(variant, parameter)`: the derivative of each
      metric with respect to each swept value, by forward-mode autodiff (`dfx.ForwardMode`)
      through the whole rollout. An exact `sgn` (`sign_width = 0`) has zero derivative.
    - `trajectories`: also keep the states every `decimate` output steps (`sim.output_dt`).
    - `devices`: default all local devices. `subset`: run only these rows of the table (their
      `variant` indices stay those of the whole table), for chunked or sharded runs.

    **Returns:**

    An `xarray.Dataset` on a `variant` dimension, one coordinate per parameter (the values),
    the metrics (NaN where the status is not `ok`), step and event counts, `status` and
    `invalid_reason`.
    """
    if stepping not in ("lockstep", "independent"):
        raise ValueError(f"stepping: must be 'lockstep' or 'independent', got {stepping!r}")
    for name, value in (("chunk_size", chunk_size), ("decimate", decimate)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name}: must be a positive integer, got {value!r}")
    steps = round((sim.t1 - sim.t0) / sim.output_dt)
    if trajectories and steps % decimate:
        raise ValueError(f"decimate: must divide the {steps} output steps, got {decimate}")
    names, paths, values = variants(loop, list(axes))
    rows = np.arange(len(values))[slice(None) if subset is None else subset]
    if rows.size == 0:
        raise ValueError(f"subset {subset}: selects none of the {len(values)} variants")
    reasons = np.array([_invalid_reason(loop, paths, values[i]) for i in rows])
    run_values = values.copy()
    if np.any(reasons != ""):
        # Invalid variants run as a valid one (their results are dropped), so that they
        # cannot slow or fail their batch.
        others = np.setdiff1d(np.arange(len(values)), rows)
        candidates = (i for i in [*rows[reasons == ""], *others])
        fill = next((i for i in candidates if not _invalid_reason(loop, paths, values[i])), None)
        if fill is None:
            raise ValueError(f"every variant is invalid, e.g. {reasons[0]}")
        run_values[rows[reasons != ""]] = values[fill]
    devices = list(jax.local_devices() if devices is None else devices)
    # One compiled shape for every chunk: each is padded to a whole number of rows per device.
    size = min(chunk_size, len(values))
    devices = devices[:size]
    size = -(-size // len(devices)) * len(devices)
    options = (sim, metrics, decimate if trajectories else None, stepping, sensitivities)
    pieces = []
    for start in range(0, rows.size, size):
        chunk = run_values[rows[start : start + size]]
        padded = np.concatenate([chunk, np.repeat(chunk[:1], size - len(chunk), axis=0)])
        out = _run_chunk(loop, tuple(paths), padded, devices, options)
        pieces.append(jax.tree.map(lambda x, n=len(chunk): x[:n], out))
    results = jax.tree.map(lambda *xs: np.concatenate(xs), *pieces)
    grid = labels([a for a in axes if not isinstance(a, MonteCarlo)])
    return _dataset(names, grid, values[rows], rows, results, reasons, sim, options[2])


def _dataset(names, grid, values, rows, results, reasons, sim, decimate):
    import xarray as xr  # slow to import, and not needed to define or run a sweep

    status = np.where(reasons != "", STATUS.index("invalid"), results["status"])
    good = status == 0
    coords = {"variant": rows}
    coords.update({name: ("variant", values[:, j]) for j, name in enumerate(names)})
    data = {}
    for key in SCALAR_METRICS:
        if key in results:
            data[key] = ("variant", np.where(good, results[key].astype(float), np.nan))
    for key in ("num_steps", "num_events"):
        data[key] = ("variant", results[key])
    for key in ("final_critic_weights", "final_actor_weights"):
        if key in results:
            data[key] = (("variant", "basis"), np.where(good[:, None], results[key], np.nan))
    if "trajectory" in results:
        for path, leaf in jax.tree_util.tree_flatten_with_path(results["trajectory"])[0]:
            name = "trajectory." + jax.tree_util.keystr(path, simple=True, separator=".")
            dims = ["variant", "time"] + [f"{name}_dim{k}" for k in range(2, leaf.ndim)]
            data[name] = (dims, leaf)
        coords["time"] = time_grid(sim.t0, sim.t1, _output_dt(sim, decimate))
    if "sensitivity" in results:
        coords["parameter"] = np.array(names, dtype=object)
        for key, value in results["sensitivity"].items():
            data[f"d_{key}"] = (("variant", "parameter"), np.where(good[:, None], value, np.nan))
    data["status"] = ("variant", np.array([STATUS[c] for c in status], dtype=object))
    data["invalid_reason"] = ("variant", reasons.astype(object))
    random = [n for n in names if n not in grid]
    attrs = {
        "grid_axes": json.dumps(grid),
        "random_axes": json.dumps(random),
        "provenance": json.dumps(provenance()),
    }
    return xr.Dataset(data, coords=coords, attrs=attrs)
