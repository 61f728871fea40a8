"""`sweep`: many variants of one closed loop, run as batched, device-split blocks.

The axes are resolved once into a table of values (variants x parameters) on a grid of one
dimension per factor (`_grid.SweepGrid`). Each block of the grid is put into the loop with
`LeafPath.set` under `jax.vmap`, so any numeric leaf of any `AbstractClosedLoop` can be swept,
and sensitivities are forward-mode derivatives through the same `set`: they hold for leaves
that enter the loop nonlinearly too.
"""

import dataclasses
import json
import math
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from typing import Literal

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import _phases as phases
from .._abstract_closed_loop import AbstractClosedLoop
from .._axes import Axis, MonteCarlo, apply, dimensions, stacked, variants
from .._closed_loop import ClosedLoopState
from .._export_cache import configured_directory, prepare
from .._leaf_path import LeafPath
from .._lockstep import simulate_lockstep
from .._observables import CONVENTIONS
from .._provenance import provenance_attrs
from .._simulate import simulate, time_grid
from .._variant_checks import invalid_reason
from ..config import MetricSettings, SimulationSettings
from ..metrics import (
    energy,
    energy_of_integral,
    rmse,
    rmse_of_integral,
    trajectory_metrics,
    window_mask,
)
from ._grid import SweepGrid
from ._metadata import result_attributes
from ._results import (
    SCALAR_METRICS,
    STATUS,
    WEIGHTS,
    ResultsLayout,
    channel_layout,
    results_dataset,
)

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


def _status_code(traj) -> jax.Array:
    finite = traj.final_finite
    ok = traj.result == dfx.RESULTS.successful
    step_limit = traj.result == dfx.RESULTS.max_steps_reached
    # A solve ended by `DivergenceStop` (no finite trial even at the smallest step) diverged.
    diverged = ~finite | (traj.result == dfx.RESULTS.dt_min_reached)
    return jnp.where(ok & finite, 0, jnp.where(ok | diverged, 1, jnp.where(step_limit, 2, 3)))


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
    out.update(num_steps=traj.num_steps, num_events=traj.num_events, status=_status_code(traj))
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
    sim, settings, decimate, stepping, sensitivities = options
    directory = configured_directory()

    def run(function, *args):
        # Kept across processes where `configure_jax` set a cache (the command line does).
        what = "the batch" if function is _lockstep else "the variants"
        out = prepare(function, loop, paths, values, *args, directory=directory, what=what)
        phases.enter("simulating")
        return jax.tree.map(np.asarray, out(loop, paths, values, *args))

    def independent():
        return run(_independent, sim, settings, decimate, sensitivities)

    if len(values) == 1 or stepping == "independent" or sensitivities:
        return independent()
    out = run(_lockstep, sim, settings, decimate)
    if np.all(out["status"] == STATUS.index("ok")):
        return out
    failed = int(np.sum(out["status"] != STATUS.index("ok")))
    phases.note(
        f"{_plural(failed, 'variant')} of a lockstep batch not ok: rerunning its "
        f"{len(values)} each on its own steps"
    )
    return independent()


def _plural(n: int, noun: str) -> str:
    return f"{n} {noun}" + ("" if n == 1 else "s")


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
                phases.note(f"{finished} of {len(work)} devices done ({_plural(rows, 'variant')})")
        pieces = [future.result() for future in futures]
    return jax.tree.map(lambda *xs: np.concatenate(xs), *pieces)


@dataclasses.dataclass(frozen=True)
class SweepPlan:
    """Everything a block of a sweep needs, resolved and checked before anything is traced:
    the loop, the leaves its parameters set, the grid of values, what each block's dataset
    holds (`layout`) and the engine's options."""

    loop: AbstractClosedLoop
    paths: tuple[LeafPath, ...]
    grid: SweepGrid
    layout: ResultsLayout
    options: tuple
    ideal_weights: np.ndarray | None
    seed: int | None

    @property
    def block_size(self) -> int:
        """The rows of one compiled call: a whole block, smaller edge blocks padded to it."""
        return math.prod(self.grid.block)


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
    channels, labels = channel_layout(loop)
    attributes = result_attributes(loop, metrics, dims)
    layout = ResultsLayout(grid, times, parameters, attributes, channels, labels)
    options = (sim, metrics, decimate if trajectories else None, stepping, sensitivities)
    ideal = metrics.ideal_weights
    seeds = [a.seed for a in axes if isinstance(a, MonteCarlo)]
    return SweepPlan(
        loop,
        tuple(paths),
        grid,
        layout,
        options,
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


def block_dataset(plan: SweepPlan, block: int | None, results: dict, reasons):
    """The dataset of block `block` (None: of the whole grid) from its `run_block` outputs,
    with the ideal weights and the sweep's attributes."""
    grid = plan.grid
    region = (
        {name: slice(0, n) for name, n in zip(grid.names, grid.shape, strict=True)}
        if block is None
        else grid.region(block)
    )
    dataset = results_dataset(plan.layout, region, results, reasons)
    if plan.ideal_weights is not None and "weight" in dataset.dims:
        dataset["ideal_weights"] = (
            "weight",
            plan.ideal_weights,
            plan.layout.attributes["ideal_weights"],
        )
    dataset.attrs.update(sweep_attributes(plan))
    return dataset


def sweep_attributes(plan: SweepPlan, seed_key: str = "MonteCarlo.seed") -> dict[str, str | int]:
    """The global attributes of a sweep's results: conventions, what the axes are, the Monte
    Carlo seed (also among the provenance, under `seed_key`) and the provenance
    (`_provenance.provenance_attrs`)."""
    grid = [d.name for d in plan.grid.dimensions if d.kind != "sample"]
    random = [n for d in plan.grid.dimensions if d.kind == "sample" for n in d.coordinates]
    attrs = {
        "Conventions": CONVENTIONS,
        "source": "robust-adp sweep",
        "grid_axes": json.dumps(grid),
        "random_axes": json.dumps(random),
    }
    if plan.seed is not None:
        attrs["monte_carlo_seed"] = int(plan.seed)
    seeds = None if plan.seed is None else {seed_key: int(plan.seed)}
    return attrs | provenance_attrs(seeds)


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
    client=None,
):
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
    - `client`: a `dask.distributed.Client`; each block then runs as a task on a worker
      (on its local devices), and the arrays come back to this process.

    **Returns:**

    An `xarray.Dataset` on the grid's dimensions (of the block's region with `block`): the
    swept values as coordinates, the metrics (NaN where the status is not `ok`), step and
    event counts, `status` and `invalid_reason`, the final weights on `weight`, each with
    `units` and `long_name`.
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
    if client is None:
        pieces = {k: run_block(plan, k, devices) for k in blocks}
    else:
        from ._dask import run_blocks_on

        pieces = run_blocks_on(client, plan, blocks)
    if block is not None:
        return block_dataset(plan, block, *pieces[block])
    total = len(plan.grid.values)
    results, reasons = None, np.empty(total, dtype=object)
    for k, (out, why) in pieces.items():
        rows = plan.grid.rows(k)
        if results is None:
            results = jax.tree.map(lambda x: np.empty((total, *x.shape[1:]), x.dtype), out)
        for full, part in zip(jax.tree.leaves(results), jax.tree.leaves(out), strict=True):
            full[rows] = part
        reasons[rows] = why
    return block_dataset(plan, None, results, reasons.astype(str))


def placeholder_results(plan: SweepPlan, rows: int) -> dict:
    """Results of `rows` variants of the shapes and types `run_block` gives for `plan`,
    without running anything (from the loop's initial state): for laying out a store."""
    sim, settings, decimate, _, sensitivities = plan.options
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
        times = len(plan.layout.times)
        out["trajectory"] = jax.tree.map(
            lambda leaf: np.zeros((rows, times, *leaf.shape), leaf.dtype), state
        )
    if sensitivities:
        count = len(plan.layout.parameters)
        out["sensitivity"] = {k: np.zeros((rows, count)) for k in _DIFFERENTIABLE if k in out}
    return out
