"""`sweep`: many variants of one closed loop, run as batched, device-split blocks.

The axes are resolved once into a table of values (variants x parameters) on a grid of one
dimension per factor (`_grid.SweepGrid`). Each block of the grid is put into the loop with
`LeafPath.set` under `jax.vmap`, so any numeric leaf of any `AbstractClosedLoop` can be swept,
and sensitivities are forward-mode derivatives through the same `set`: they hold for leaves
that enter the loop nonlinearly too.
"""

import dataclasses
import math
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from typing import Literal

import diffrax as dfx
import equinox as eqx
import jax
import numpy as np

from .. import phases
from .._abstract_closed_loop import AbstractClosedLoop
from .._axes import Axis, MonteCarlo, apply, dimensions, stacked, variants
from .._closed_loop import ClosedLoopState
from .._leaf_path import LeafPath
from .._variant_checks import invalid_reason
from ..engine import STATUS as STATUS
from ..engine import (
    MetricSettings,
    SimulationSettings,
    compile_call,
    simulate,
    simulate_lockstep,
    status_code,
    time_grid,
)
from ..metrics import (
    energy,
    energy_of_integral,
    rmse,
    rmse_of_integral,
    trajectory_metrics,
    window_mask,
)
from ._grid import SweepGrid

SCALAR_METRICS = (
    "rmse",
    "energy",
    "critic_weight_error",
    "actor_weight_error",
    "observer_convergence_time",
)
WEIGHTS = ("final_critic_weights", "final_actor_weights")

# Names the results use for their own variables and dimensions, which an axis may not take.
RESERVED = (
    *SCALAR_METRICS,
    *WEIGHTS,
    *(f"d_{key}" for key in SCALAR_METRICS),
    "num_steps",
    "num_events",
    "status",
    "invalid_reason",
    "ideal_weights",
    "weight",
    "critic_weight",
    "actor_weight",
    "parameter",
    "time",
    "base",
)
# The convergence time is piecewise constant in the parameters: no useful derivative.
_DIFFERENTIABLE = ("rmse", "energy", "critic_weight_error", "actor_weight_error")


def _measure(traj, settings: MetricSettings, sim: SimulationSettings, keep_states: bool) -> dict:
    """The metrics, step counts and status of one trajectory (all arrays, so it vmaps)."""
    components = settings.error_components
    components = None if components is None else np.asarray(components)
    if isinstance(traj.final_state, ClosedLoopState):
        out = trajectory_metrics(
            traj,
            components=components,
            ideal=settings.ideal_weights,
            settle_fraction=settings.settle_fraction,
            rmse_reduction=settings.rmse_reduction,
            rmse_window=settings.rmse_window,
            sample_dt=sim.sample_dt,
        )
    elif traj.integrals is not None:
        # Another loop has the integrands every loop declares, but no learner or observer.
        squared = traj.integrals.squared_tracking_error
        squared = squared if components is None else squared[..., components]
        out = {
            "rmse": rmse_of_integral(squared, sim.t1 - sim.t0, reduction=settings.rmse_reduction),
            "energy": energy_of_integral(traj.integrals.absolute_plant_input, sim.sample_dt),
        }
    else:
        # Another loop has the samples every loop declares, but no learner or observer state.
        error = traj.tracking_error if components is None else traj.tracking_error[..., components]
        mask = window_mask(traj.sample_ts, settings.rmse_window)
        out = {
            "rmse": rmse(error, reduction=settings.rmse_reduction, mask=mask),
            "energy": energy(traj.plant_input),
        }
    out.update(num_steps=traj.num_steps, num_events=traj.num_events, status=status_code(traj))
    if keep_states:
        out["trajectory"] = traj.states
    return out


def _metric_options(loop, settings: MetricSettings) -> dict:
    """`simulate`'s options for what the metrics read: with integrals, the integrands beside
    the state and, on the sample grid, only the observer's estimation error (its
    convergence time is a sampled definition), or no grid at all."""
    if not settings.integrals:
        return {}
    state = eqx.filter_eval_shape(loop.init)
    observed = isinstance(state, ClosedLoopState) and state.observer is not None
    return {"integrals": True, "sampled": ("estimation_error",) if observed else ()}


def _output_dt(sim: SimulationSettings, decimate: int | None) -> float:
    """The stored states' step: every `decimate` output steps, or only the end."""
    return sim.t1 - sim.t0 if decimate is None else sim.output_dt * decimate


def _independent(loop, paths, values, sim, settings, decimate, sensitivities):
    """Each row on its own steps (vmapped solves); with `sensitivities`, also the Jacobian of
    the differentiable metrics with respect to the row (forward mode, one column per value)."""
    # Under vmap the unrolled Tsit5 is faster per step; under forward-mode sensitivities it
    # made the longest compile of any sweep, so those keep diffrax's (benchmarks/RESULTS.md).
    options = (sim if sensitivities else sim.without_reverse_mode()).simulate_options()
    options["output_dt"] = _output_dt(sim, decimate)
    options.update(_metric_options(loop, settings))

    def run(row):
        # Nothing is reverse-differentiated: plain loops, whose tracing is far cheaper than
        # the checkpointed ones reverse mode needs.
        loop_row = apply(loop, paths, row)
        traj = simulate(loop_row, sim.t1, adjoint=dfx.ForwardMode(), **options)
        out = _measure(traj, settings, sim, decimate is not None)
        return {k: out[k] for k in _DIFFERENTIABLE if k in out}, out

    def with_sensitivities(row):
        jacobian, out = jax.jacfwd(run, has_aux=True)(row)
        return {**out, "sensitivity": jacobian}

    return jax.vmap(with_sensitivities if sensitivities else lambda row: run(row)[1])(values)


def _lockstep(loop, paths, values, sim, settings, decimate):
    """The rows integrated as one ODE with common steps (`LockstepBatch`); each row's events
    (covariance resets) are its own."""
    options = sim.simulate_options() | {"output_dt": _output_dt(sim, decimate)}
    options.update(_metric_options(loop, settings))
    batch = stacked(loop, paths, values)
    trajs = simulate_lockstep(batch, sim.t1, adjoint=dfx.ForwardMode(), **options)
    return jax.vmap(lambda traj: _measure(traj, settings, sim, decimate is not None))(trajs)


def _run_piece(loop, paths, values, options) -> dict:
    """One device's rows: in lockstep where that applies, else each on its own steps.

    Lockstep needs no sensitivities, and one row gains nothing from it. A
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
    sim, settings, decimate = options.sim, options.metrics, options.decimate

    def run(function, *args):
        # Kept across processes where the application installed its cache (the command line).
        what = "the batch" if function is _lockstep else "the variants"
        out = compile_call(function, loop, paths, values, *args, what=what)
        phases.enter("simulating")
        return jax.tree.map(np.asarray, out(loop, paths, values, *args))

    def independent():
        return run(_independent, sim, settings, decimate, options.sensitivities)

    if len(values) == 1 or options.stepping == "independent" or options.sensitivities:
        return independent()
    out = run(_lockstep, sim, settings, decimate)
    if np.all(out["status"] == STATUS.index("ok")):
        return out
    failed = int(np.sum(out["status"] != STATUS.index("ok")))
    phases.note(
        f"{phases.count(failed, 'variant')} of a lockstep batch not ok: rerunning its "
        f"{len(values)} each on its own steps"
    )
    return independent()


def _run_chunk(loop, paths, values, devices, options) -> dict:
    """Split a chunk's rows over `devices`, one contiguous slice and host thread each.

    Each device then stops at its own slowest variant (XLA's CPU devices otherwise run one
    after another). A GSPMD-sharded `vmap` synchronises the devices at every solver step and
    was slower on two CPU devices than on one; `shard_map` was slower than the threads, and
    neither it nor `pmap` traces the event root finder of covariance resetting.
    """
    dynamic, static = eqx.partition(loop, eqx.is_array)

    def one(item):
        piece, device = item
        placed = eqx.combine(jax.device_put(dynamic, device), static)
        return _run_piece(placed, paths, jax.device_put(piece, device), options)

    work = list(zip(np.array_split(values, len(devices)), devices, strict=True))
    with ThreadPoolExecutor(len(work)) as pool:
        futures = {pool.submit(one, item): k for k, item in enumerate(work)}
        for finished, future in enumerate(as_completed(futures), start=1):
            if len(work) > 1 and future.exception() is None:
                rows = len(work[futures[future]][0])
                phases.note(
                    f"{finished} of {len(work)} devices done ({phases.count(rows, 'variant')})"
                )
        pieces = [future.result() for future in futures]
    return jax.tree.map(lambda *xs: np.concatenate(xs), *pieces)


@dataclasses.dataclass(frozen=True)
class SweepOptions:
    """How every block of a sweep is simulated and measured: the time window and solver, the
    metric settings, the kept states' step in output steps (None: none kept), the stepping
    and whether sensitivities are taken."""

    sim: SimulationSettings
    metrics: MetricSettings
    decimate: int | None
    stepping: Literal["lockstep", "independent"]
    sensitivities: bool


@dataclasses.dataclass(frozen=True)
class SweepPlan:
    """Everything a block of a sweep needs, resolved and checked before anything is traced:
    the loop, the leaves its parameters set, the grid of values, the engine's options, the
    times of kept states (None: none kept), the names of the swept values (the columns of
    sensitivities), the ideal weights and the Monte Carlo seed."""

    loop: AbstractClosedLoop
    paths: tuple[LeafPath, ...]
    grid: SweepGrid
    options: SweepOptions
    times: np.ndarray | None
    parameters: tuple[str, ...]
    ideal_weights: np.ndarray | None
    seed: int | None

    @property
    def block_size(self) -> int:
        """The rows of one compiled call: a whole block, smaller edge blocks padded to it."""
        return math.prod(self.grid.block)


class SweepResults(eqx.Module):
    """The outputs of a sweep, one row per variant of `block` (None: of the whole grid) in C
    order over its region: `outputs` holds the metrics, `num_steps`, `num_events`, `status`
    (an index into `STATUS`), the final weights and, where asked for, the kept states
    (`trajectory`) and the sensitivities; `invalid_reason` says why a variant's values are
    refused ("" where they are not; such a variant's outputs are those of another variant).
    `plan` gives the grid, the swept values (`plan.grid.values`) and their names."""

    plan: SweepPlan = eqx.field(static=True)
    block: int | None = eqx.field(static=True)
    outputs: dict
    invalid_reason: np.ndarray

    @property
    def status(self) -> np.ndarray:
        """The status of each variant by name (`STATUS`), "invalid" where it is refused."""
        names = np.asarray(STATUS, dtype=object)[np.asarray(self.outputs["status"])]
        return np.where(self.invalid_reason != "", "invalid", names).astype(str)


def plan_sweep(
    loop: AbstractClosedLoop,
    axes: Sequence[Axis],
    *,
    sim: SimulationSettings,
    metrics: MetricSettings = MetricSettings(),
    chunk_size: int = 256,
    stepping: str = "lockstep",
    sensitivities: bool = False,
    trajectories: bool = False,
    decimate: int = 10,
) -> SweepPlan:
    """The checked `SweepPlan` of `sweep`'s arguments; `ValueError` (one line) for a bad one."""
    if stepping not in ("lockstep", "independent"):
        raise ValueError(f"stepping: must be 'lockstep' or 'independent', got {stepping!r}")
    for name, value in (("chunk_size", chunk_size), ("decimate", decimate)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name}: must be a positive integer, got {value!r}")
    steps = round((sim.t1 - sim.t0) / sim.output_dt)
    if trajectories and steps % decimate:
        raise ValueError(f"decimate: must divide the {steps} output steps, got {decimate}")
    axes = list(axes)
    dims = dimensions(axes, RESERVED)
    _, paths, values = variants(loop, axes)
    grid = SweepGrid.of(dims, values, chunk_size)
    times = None
    if trajectories:
        times = np.asarray(time_grid(sim.t0, sim.t1, _output_dt(sim, decimate)))
    parameters = tuple(name for d in dims for name in d.coordinates)
    options = SweepOptions(
        sim, metrics, decimate if trajectories else None, stepping, sensitivities
    )
    ideal = metrics.ideal_weights
    seeds = [a.seed for a in axes if isinstance(a, MonteCarlo)]
    return SweepPlan(
        loop,
        tuple(paths),
        grid,
        options,
        times,
        parameters,
        None if ideal is None else np.asarray(ideal, dtype=float),
        seeds[0] if seeds else None,
    )


def run_block(plan: SweepPlan, block: int, devices=None) -> tuple[dict, np.ndarray]:
    """`(results, reasons)` of the variants of block `block` (C order over its region): the
    engine's outputs per variant, and why each is invalid ("" where it is not).

    Invalid variants run with the values of a valid one (their results are dropped), so that
    they cannot slow or fail their batch; `ValueError` if no variant of the sweep is valid."""
    loop, paths, values = plan.loop, list(plan.paths), plan.grid.values
    rows = plan.grid.rows(block)
    reasons = np.array([invalid_reason(loop, paths, values[i]) for i in rows])
    run_values = values[rows].copy()
    if np.any(reasons != ""):
        others = np.setdiff1d(np.arange(len(values)), rows)
        candidates = (i for i in [*rows[reasons == ""], *others])
        fill = next((i for i in candidates if not invalid_reason(loop, paths, values[i])), None)
        if fill is None:
            raise ValueError(f"every variant is invalid, e.g. {reasons[0]}")
        run_values[reasons != ""] = values[fill]
    devices = list(jax.local_devices() if devices is None else devices)[: plan.block_size]
    # One compiled shape for every block: a whole number of rows per device.
    size = -(-plan.block_size // len(devices)) * len(devices)
    padded = np.concatenate([run_values, np.repeat(run_values[:1], size - len(rows), axis=0)])
    out = _run_chunk(loop, tuple(paths), padded, devices, plan.options)
    return jax.tree.map(lambda x: x[: len(rows)], out), reasons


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
    block: int | None = None,
) -> SweepResults:
    """Simulate every variant of `loop` that `axes` describe, and measure each.

    The axes give a grid of values: one dimension per factor in the order given (a grid axis,
    a `Zip` of axes that vary together, the samples of a `MonteCarlo`), each variant `loop`
    with one point of it set (`LeafPath.set`: a scalar into a vector leaf sets every
    element). Blocks of at most `chunk_size` variants (hyper-rectangles of the grid, filled
    along the last dimensions first) run as one compiled call each, split over `devices`;
    with `stepping = "lockstep"` the variants on a device share their steps (each variant's
    error still controlled), with "independent" each takes its own. A variant that fails
    (step limit, non-finite state) is flagged in `status`; one whose values fail the checks
    of the Module they set (a negative gain), or the plant's check at the variant's initial
    state (an inertia `M(q0)` that is not positive definite), is `invalid` and not run
    (`_variant_checks.invalid_reason`).

    A lockstep batch (a device's share of a block) in which any variant is not ok is rerun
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
      A dimension is named by the axis's `name`, else by its leaf (`"plant.zeta.0"`:
      `zeta_0`); the samples are `sample`. Two equal names are refused: set `name`.
    - `sim`: the time window, sampling and solver; `metrics`: what the metrics measure.
    - `sensitivities`: also `d_<metric>` on `parameter`: the derivative of each metric with
      respect to each swept value, by forward-mode autodiff (`dfx.ForwardMode`) through the
      whole rollout. An exact `sgn` (`sign_width = 0`) has zero derivative.
    - `trajectories`: also keep the states every `decimate` output steps (`sim.output_dt`).
    - `devices`: default all local devices. `block`: run only this block (numbered in C
      order over the grid of blocks), for chunked or distributed runs.

    **Returns:**

    A `SweepResults`: the engine's outputs per variant (metrics, step and event counts,
    status, final weights), with the plan that gives the grid and the swept values.
    `robust_adp.app.labelled` makes it an `xarray.Dataset` on the grid's dimensions, with
    units and long names; `robust_adp.app.sweep` runs on a Dask cluster as well.
    """
    plan = plan_sweep(
        loop,
        axes,
        sim=sim,
        metrics=metrics,
        chunk_size=chunk_size,
        stepping=stepping,
        sensitivities=sensitivities,
        trajectories=trajectories,
        decimate=decimate,
    )
    if block is not None:
        plan.grid.region(block)  # checks the number
    blocks = list(range(plan.grid.num_blocks)) if block is None else [block]
    return collect(plan, block, {k: run_block(plan, k, devices) for k in blocks})


def collect(plan: SweepPlan, block: int | None, pieces: dict) -> SweepResults:
    """The `SweepResults` of `block` (None: of the whole grid) from `run_block`'s outputs of
    each block, by block number."""
    if block is not None:
        out, why = pieces[block]
        return SweepResults(plan, block, out, np.asarray(why, dtype=str))
    total = len(plan.grid.values)
    results, reasons = None, np.empty(total, dtype=object)
    for k, (out, why) in pieces.items():
        rows = plan.grid.rows(k)
        if results is None:
            results = jax.tree.map(lambda x: np.empty((total, *x.shape[1:]), x.dtype), out)
        for full, part in zip(jax.tree.leaves(results), jax.tree.leaves(out), strict=True):
            full[rows] = part
        reasons[rows] = why
    return SweepResults(plan, None, results, reasons.astype(str))


def placeholder_results(plan: SweepPlan, rows: int) -> dict:
    """Results of `rows` variants of the shapes and types `run_block` gives for `plan`,
    without running anything (from the loop's initial state): for laying out a store."""
    settings, decimate = plan.options.metrics, plan.options.decimate
    state = eqx.filter_eval_shape(plan.loop.init)
    out = {key: np.zeros(rows) for key in ("rmse", "energy")}
    if isinstance(state, ClosedLoopState):
        if state.learner is not None:
            learner = state.learner
            out["final_critic_weights"] = np.zeros((rows, *learner.critic_weights.shape))
            out["final_actor_weights"] = np.zeros((rows, *learner.actor_weights.shape))
            if settings.ideal_weights is not None:
                out["critic_weight_error"] = np.zeros(rows)
                out["actor_weight_error"] = np.zeros(rows)
        if state.observer is not None:
            out["observer_convergence_time"] = np.zeros(rows)
    out.update(
        num_steps=np.zeros(rows, np.int64),
        num_events=np.zeros(rows, np.int64),
        status=np.zeros(rows, np.int64),
    )
    if decimate is not None:
        times = len(plan.times)
        out["trajectory"] = jax.tree.map(
            lambda leaf: np.zeros((rows, times, *leaf.shape), leaf.dtype), state
        )
    if plan.options.sensitivities:
        count = len(plan.parameters)
        out["sensitivity"] = {k: np.zeros((rows, count)) for k in _DIFFERENTIABLE if k in out}
    return out
