import dataclasses
import functools
from collections.abc import Callable

import diffrax as dfx
import equinox as eqx
import equinox.internal as eqxi
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from .._abstract_closed_loop import AbstractClosedLoop, MetricIntegrands, Samples
from .._closed_loop import ClosedLoopState
from .._custom_types import Array, PyTree
from ._integrate import LaneEvents, SaveGrid, integrate
from ._rk4 import RK4
from ._tsit5 import UnrolledTsit5

SOLVERS = {
    "euler": dfx.Euler,
    "heun": dfx.Heun,
    "midpoint": dfx.Midpoint,
    "ralston": dfx.Ralston,
    "bosh3": dfx.Bosh3,
    "rk4": RK4,
    "tsit5": dfx.Tsit5,
    "tsit5_unrolled": UnrolledTsit5,
    "dopri5": dfx.Dopri5,
    "dopri8": dfx.Dopri8,
    "kvaerno3": dfx.Kvaerno3,
    "kvaerno5": dfx.Kvaerno5,
}


class Trajectory(eqx.Module):
    """What `simulate` returns.

    - `ts`, `states`: the state on the output grid (every `output_dt`).
    - `sample_ts`, `tracking_error`, `plant_input`, `estimation_error`: the metric samples
      (every `sample_dt`); `estimation_error` is `Delta - Delta_hat` of the observer.
    - `final_state`: the state at `t1`.
    - `event_times`: times of the applied events, padded with `inf`; `num_events`.
    - `num_steps`, `num_accepted_steps`, `num_rejected_steps`: solver statistics.
    - `result`: diffrax's result code of the last solve (`dfx.RESULTS.successful` if fine).
    - `integrals`: with `simulate(..., integrals=True)`, the integrals over the run of the
      metrics' integrands (`MetricIntegrands`: `|e|^2` and `|tau|` per component), else None.

    Without a sample grid (`sample_dt=None`) the metric samples have no rows.
    """

    ts: Array
    states: ClosedLoopState
    sample_ts: Array
    tracking_error: Array
    plant_input: Array
    estimation_error: Array
    final_state: ClosedLoopState
    event_times: Array
    num_events: Array
    num_steps: Array
    num_accepted_steps: Array
    num_rejected_steps: Array
    result: dfx.RESULTS
    integrals: MetricIntegrands | None = None

    @property
    def ok(self) -> Array:
        return self.result == dfx.RESULTS.successful

    @property
    def final_finite(self) -> Array:
        """Whether every entry of the final state is finite."""
        leaves = jax.tree.leaves(self.final_state)
        return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


# The outcome of a run, by `status_code`'s number; "invalid" is a sweep's variant not run.
STATUS = ("ok", "non_finite", "step_limit", "failed", "invalid")


def status_code(trajectory: Trajectory) -> Array:
    """The outcome of `trajectory` as an index into `STATUS` (traceable, so it vmaps): `ok`
    for a successful solve with a finite final state; `non_finite` where the final state is
    not finite or the solve was stopped for divergence (no finite trial step even at the
    smallest step size); `step_limit` where it reached `max_steps`; `failed` otherwise."""
    finite = trajectory.final_finite
    ok = trajectory.result == dfx.RESULTS.successful
    step_limit = trajectory.result == dfx.RESULTS.max_steps_reached
    diverged = ~finite | (trajectory.result == dfx.RESULTS.dt_min_reached)
    return jnp.where(ok & finite, 0, jnp.where(ok | diverged, 1, jnp.where(step_limit, 2, 3)))


def time_grid(t0: float, t1: float, dt: float) -> np.ndarray:
    """`t0, t0 + dt, ..., t1`; raises `ValueError` unless `dt` divides `t1 - t0`."""
    count = int(round((t1 - t0) / dt))
    if not np.isclose(t0 + count * dt, t1, rtol=0, atol=1e-9 * max(1.0, abs(t1))):
        raise ValueError(f"the run length {t1 - t0:g} is not a whole number of steps {dt:g}")
    grid = t0 + dt * np.arange(count + 1)
    # `t0 + count * dt` can round past `t1` (0.1 * 3 > 0.3), a save time diffrax refuses.
    grid[-1] = t1
    return grid


def zero_cotangent_safe(fn: Callable) -> Callable:
    """`fn(t, y, loop)`, the same values, with a VJP that maps an all-zero cotangent to zero.

    An adaptive solve keeps a trial step only if it is accepted (`jnp.where(keep_step, new,
    old)` in diffrax's loop), and a rejected one may have overflowed: at high gains the first
    trial step of the TV-RISE arm reaches `|s| ~ 1e43`, where the critic's `sigma' lam sigma`
    is `inf` and `lam' = -kc lam sigma sigma' lam / (1 + sigma' lam sigma)` is `nan`. The
    forward pass discards that step; reverse mode pulls the discarded branch's zero cotangent
    back through its stages, and `0 * inf = nan` in their partials made the whole gradient
    NaN (the `jnp.where` trap of the JAX FAQ, one level up). As `J' 0 = 0` for any `J`, an
    evaluation whose result gets no cotangent contributes zero here; any other cotangent is
    pulled back as usual. Reverse mode only: a custom VJP has no JVP.
    """

    def call(t, y, loop):
        dynamic, static = eqx.partition((t, y, loop), eqx.is_array)
        return _zero_cotangent_safe_call(fn, static, dynamic)

    return call


@functools.partial(jax.custom_vjp, nondiff_argnums=(0, 1))
def _zero_cotangent_safe_call(fn, static, dynamic):
    return fn(*eqx.combine(dynamic, static))


def _zero_cotangent_safe_fwd(fn, static, dynamic):
    return jax.vjp(lambda d: fn(*eqx.combine(d, static)), dynamic)


def _inexact(x) -> bool:
    return jnp.issubdtype(x.dtype, jnp.inexact)


def _zero_cotangent_safe_bwd(fn, static, pullback, cotangent):
    zero = jnp.all(jnp.stack([jnp.all(c == 0) for c in jax.tree.leaves(cotangent) if _inexact(c)]))
    (grads,) = pullback(cotangent)
    return (jax.tree.map(lambda g: jnp.where(zero, 0, g) if _inexact(g) else g, grads),)


_zero_cotangent_safe_call.defvjp(_zero_cotangent_safe_fwd, _zero_cotangent_safe_bwd)


def _all_finite(tree) -> Array:
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.array(True)


class AbstractWrappedController(dfx.AbstractAdaptiveStepSizeController):
    """An adaptive controller that wraps another (a `dfx.PIDController`): its tolerances,
    norm and direction are the wrapped one's; subclasses adjust its step decisions, stopping
    what is not finite below `dead_dt`."""

    controller: eqx.AbstractVar[dfx.AbstractAdaptiveStepSizeController]
    dead_dt: eqx.AbstractVar[float]

    @property
    def rtol(self):
        return self.controller.rtol

    @property
    def atol(self):
        return self.controller.atol

    @property
    def norm(self):
        return self.controller.norm

    def wrap(self, direction):
        return eqx.tree_at(lambda c: c.controller, self, self.controller.wrap(direction))


class DivergenceStop(AbstractWrappedController):
    """An adaptive controller that ends the solve, as `dt_min_reached`, once a trial step is
    not finite even at a step of `dead_dt` or less.

    Above `dead_dt` a non-finite trial is rejected and shrunk as usual, so a loop that only
    needs small steps gets them; below it the solution has left every representable value
    (an overflowing update law, say), and the solve ends there instead of rejecting trial
    after trial until `max_steps`. The stop depends on the loop's own trials only, the same
    rule a lockstep batch applies to each of its variants (`LockstepController`).

    **Arguments:**

    - `controller`: the adaptive controller (a `dfx.PIDController`).
    - `dead_dt`: the step below which a non-finite trial ends the solve.
    """

    controller: dfx.AbstractAdaptiveStepSizeController
    dead_dt: float = eqx.field(static=True)

    def init(self, terms, t0, t1, y0, dt0, args, func, error_order):
        return self.controller.init(terms, t0, t1, y0, dt0, args, func, error_order)

    def adapt_step_size(
        self, t0, t1, y0, y1_candidate, args, y_error, error_order, controller_state
    ):
        keep, next_t0, next_t1, made_jump, state, result = self.controller.adapt_step_size(
            t0, t1, y0, y1_candidate, args, y_error, error_order, controller_state
        )
        trial_finite = _all_finite(y1_candidate) & _all_finite(y_error)
        # A step of no size (NaN: the first step guessed from a vector field that overflows
        # at the initial state) is as dead as one below `dead_dt`.
        dead = ~trial_finite & ~(t1 - t0 > self.dead_dt)
        result = dfx.RESULTS.where(dead, dfx.RESULTS.dt_min_reached, result)
        return keep, next_t0, next_t1, made_jump, state, result


def _stopped_on_divergence(controller: dfx.AbstractStepSizeController, span: float):
    """An adaptive controller stopped on divergence (`DivergenceStop`, at a step of
    `1e-12 * span`), unless it is a wrapped one already (lockstep's own rule)."""
    if not isinstance(controller, dfx.AbstractAdaptiveStepSizeController):
        return controller
    if isinstance(controller, AbstractWrappedController):
        return controller
    return DivergenceStop(controller, dead_dt=1e-12 * span)


def _clipped_at_jumps(
    loop: AbstractClosedLoop, controller: dfx.AbstractStepSizeController, span: float
):
    """An adaptive controller whose steps end exactly at the loop's jump times, stopped on
    divergence (`DivergenceStop`, at a step of `1e-12 * span`)."""
    controller = _stopped_on_divergence(controller, span)
    if not isinstance(controller, dfx.AbstractAdaptiveStepSizeController):
        return controller
    # Where the steps stop is not differentiated: with a derivative, every step time depends
    # on the jump times, and the zero cotangent of a rejected trial step pulls `dt * f` back
    # as `0 * inf = nan` where `f` overflowed (see `zero_cotangent_safe`) into `t_off`.
    jumps = jax.lax.stop_gradient(loop.jump_times())
    if jumps.shape[0] == 0:
        return controller
    return dfx.ClipStepSizeController(controller, jump_ts=jumps)


class _WithIntegrals(eqx.Module):
    """The integrated state: the loop's state (as it is, or packed) with the integrals of the
    metrics' integrands beside it (None without them)."""

    state: PyTree
    integrals: MetricIntegrands | None


class _NormOfState(eqx.Module):
    """A controller's norm of the loop's own state only: the integrals beside it follow the
    steps the state's error sets."""

    norm: Callable = eqx.field(static=True)

    def __call__(self, error: _WithIntegrals):
        return self.norm(error.state)


def _norm_of_state(controller):
    if isinstance(controller, dfx.PIDController):
        return eqx.tree_at(lambda c: c.norm, controller, _NormOfState(controller.norm))
    if isinstance(controller, AbstractWrappedController | dfx.ClipStepSizeController):
        inner = _norm_of_state(controller.controller)
        return eqx.tree_at(lambda c: c.controller, controller, inner)
    return controller


# At most this many float64 entries (512 bytes) per packed piece of one loop's state. XLA's
# CPU runtime runs a loop body's operations one after another in the calling thread only
# while every buffer they use is at most 512 bytes; one larger buffer and it schedules the
# whole body as a task graph on its thread pool, at a cost per operation.
_PIECE = 64


class _Packing(eqx.Module):
    """The loop's state as a few flat arrays, so that the solver's own work per step (its
    stage combinations, error norm, accept/reject) is a few operations, not a few per leaf:
    for one loop, pieces of at most `_PIECE` entries; for a batch (`lanes`), one
    `(lanes, size)` array."""

    unravel: Callable = eqx.field(static=True)
    bounds: tuple[int, ...] = eqx.field(static=True)
    lanes: tuple[int, ...] = eqx.field(static=True)

    def pack(self, tree) -> tuple:
        if self.lanes == ():
            flat = jax.flatten_util.ravel_pytree(tree)[0]
            return tuple(flat[a:b] for a, b in zip(self.bounds[:-1], self.bounds[1:], strict=True))
        return (jax.vmap(lambda one: jax.flatten_util.ravel_pytree(one)[0])(tree),)

    def unpack(self, pieces: tuple):
        if self.lanes == ():
            return self.unravel(jnp.concatenate(pieces))
        return jax.vmap(self.unravel)(pieces[0])


def _packing(y0, lanes: tuple[int, ...]) -> _Packing | None:
    """How to pack `y0`; None where its leaves are not all of one floating dtype."""
    leaves = jax.tree.leaves(y0)
    dtypes = {jnp.result_type(x) for x in leaves}
    if len(dtypes) != 1 or not jnp.issubdtype(dtypes.pop(), jnp.floating):
        return None
    one = y0 if lanes == () else jax.tree.map(lambda x: x[0], y0)
    flat, unravel = jax.flatten_util.ravel_pytree(one)
    size = flat.shape[0]
    if lanes == ():
        bounds = (*range(0, size, _PIECE), size)
    else:
        bounds = (0, size)
    return _Packing(unravel, bounds, lanes)


class _Problem(eqx.Module):
    """What both integration loops integrate: the initial state, the vector field, and how
    to read the loop's state from the integrated one (packed or not, with the integrals
    beside it or not)."""

    y0: _WithIntegrals
    sampled: tuple[str, ...] = eqx.field(static=True)
    packing: _Packing | None

    @property
    def integrals(self) -> bool:
        return self.y0.integrals is not None

    def samples(self, t, y, loop) -> dict:
        """The sampled fields of the loop's samples at `(t, y)`."""
        samples = loop.samples(t, self.state(y))
        return {name: getattr(samples, name) for name in self.sampled}

    def field(self, t, y, loop):
        state = self.state(y)
        if self.integrals:
            derivative, integrands = loop.vector_field_with_integrands(t, state)
        else:
            derivative, integrands = loop.vector_field(t, state), None
        return _WithIntegrals(self._pack(derivative), integrands)

    def state(self, y):
        return y.state if self.packing is None else self.packing.unpack(y.state)

    def with_state(self, y, state):
        return _WithIntegrals(self._pack(state), y.integrals)

    def _pack(self, tree):
        return tree if self.packing is None else self.packing.pack(tree)


def _problem(
    loop: AbstractClosedLoop, t0: float, integrals: bool, sampled, packed: bool = False
) -> _Problem:
    y0 = loop.init()
    zeros = None
    if integrals:
        shapes = jax.eval_shape(lambda: loop.vector_field_with_integrands(t0, y0)[1])
        zeros = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)
    packing = _packing(y0, loop.lanes) if packed else None
    state = y0 if packing is None else packing.pack(y0)
    return _Problem(_WithIntegrals(state, zeros), sampled, packing)


def _no_samples(loop: AbstractClosedLoop, t0: float, y0) -> Samples:
    one = jax.eval_shape(lambda: loop.samples(t0, y0))
    return jax.tree.map(lambda x: jnp.zeros((0,) + x.shape, x.dtype), one)


def _with_samples(loop: AbstractClosedLoop, t0: float, y0, saved: dict | None) -> Samples:
    """The saved fields on their grid, the others without rows."""
    empty = _no_samples(loop, t0, y0)
    if saved is None:
        return empty
    return Samples(**{name: saved.get(name, getattr(empty, name)) for name in SAMPLED})


# The fields of `Samples`, which `simulate` may keep on its sample grid.
SAMPLED = ("tracking_error", "plant_input", "estimation_error")


_STAT_KEYS = ("num_steps", "num_accepted_steps", "num_rejected_steps")


def _trajectory(
    *,
    output_ts,
    sample_ts,
    samples: Samples,
    states,
    final_state,
    event_times,
    num_events,
    stats,
    result,
    integrals=None,
) -> Trajectory:
    return Trajectory(
        ts=output_ts,
        states=states,
        sample_ts=sample_ts,
        tracking_error=samples.tracking_error,
        plant_input=samples.plant_input,
        estimation_error=samples.estimation_error,
        final_state=final_state,
        event_times=event_times,
        num_events=jnp.asarray(num_events, dtype=jnp.int32),
        num_steps=stats[0],
        num_accepted_steps=stats[1],
        num_rejected_steps=stats[2],
        result=result,
        integrals=integrals,
    )


@dataclasses.dataclass(frozen=True)
class _Window:
    """What both integration loops take besides the loop and its problem: the time window,
    the solver and its step-size controller, the first or fixed step, the step and event
    limits, and the grids of samples (None: none) and of kept states."""

    t0: float
    t1: float
    solver: dfx.AbstractSolver
    controller: dfx.AbstractStepSizeController
    dt0: float | None
    max_steps: int
    max_events: int
    sample_ts: Array | None
    output_ts: Array


class _SegmentCarry(eqx.Module):
    """The state of the loop over solves between events: where the next solve starts, the
    samples and states collected so far (on their whole grids), the events applied, the step
    statistics and the last solve's result."""

    t_start: Array
    state: PyTree
    samples: dict | None
    states: ClosedLoopState
    event_times: Array
    num_events: Array
    stats: Array
    result: dfx.RESULTS


def simulate(
    loop: AbstractClosedLoop,
    t1: float,
    *,
    t0: float = 0.0,
    solver: dfx.AbstractSolver = dfx.Tsit5(),
    stepsize_controller: dfx.AbstractStepSizeController = dfx.PIDController(rtol=1e-6, atol=1e-6),
    dt0: float | None = None,
    max_steps: int = 2_000_000,
    max_events: int = 256,
    sample_dt: float | None = 1e-3,
    output_dt: float = 1e-2,
    progress: bool = False,
    adjoint: dfx.AbstractAdjoint = dfx.RecursiveCheckpointAdjoint(),
    integrals: bool = False,
    sampled: tuple[str, ...] = SAMPLED,
) -> Trajectory:
    """Integrate a closed loop from `t0` to `t1` with diffrax.

    Metrics are sampled exactly on the grid `t0, t0 + sample_dt, ..., t1` (the thesis's
    sums over samples every 1 ms, (3.44)-(3.45)); the full state is kept every `output_dt`.
    Discrete events declared by the loop (covariance resets, (3.25)) are located by root
    finding and the jump is applied there, so the reset is exact. Failures (step limit,
    non-finite values) are reported in `result`, never raised, so one diverging variant in a
    `vmap` leaves the others intact.

    Pure and traceable: wrap in `eqx.filter_jit`, `jax.vmap` over loops, differentiate.

    Two integration loops, the same method and tolerances: with `adjoint=dfx.ForwardMode()`
    (forward-mode derivatives, or none) a plain `lax` loop over the solver's steps
    (`robust_adp/_integrate.py`): the grids are saved from each step's dense output, an
    event is located inside the step that crossed and the solve goes on from it; with the
    default adjoint (reverse mode) or `progress`, `diffrax.diffeqsolve`, restarted after
    each event. Their results agree to the solver's error (not bit for bit: their step
    sequences differ in the last digits). A batch integrated together with events
    (`LockstepBatch`) needs the first.

    **Arguments:**

    - `loop`: any `AbstractClosedLoop`.
    - `t1`, `t0`: the time window.
    - `solver`, `stepsize_controller`, `dt0`, `max_steps`, `adjoint`: as for
      `diffrax.diffeqsolve` (`dt0` is the fixed step of a `dfx.ConstantStepSize`, or the first
      step of an adaptive solve; None lets diffrax choose it). An adaptive controller's steps
      are clipped at the loop's jump times. The default adjoint supports reverse mode; pass
      `dfx.ForwardMode()` for `jax.jvp`/`jax.jacfwd` (cheaper with few parameters) or where
      nothing is differentiated.
    - `max_events`: the most discrete events one run (one variant of a batch) may apply
      (more is reported as a step limit).
    - `sample_dt`, `output_dt`: the metric sampling step (None: no samples) and the stored
      state's step. `sampled`: which fields of `Samples` the grid keeps (the others have
      no rows).
    - `progress`: show diffrax's progress bar.
    - `integrals`: also integrate the metrics' integrands (`MetricIntegrands`) beside the
      state, without their own error control (`Trajectory.integrals`): the RMSE and energy
      without a sample grid (`metrics.trajectory_metrics`).
    """
    if isinstance(stepsize_controller, dfx.ConstantStepSize) and dt0 is None:
        raise ValueError("dt0: a fixed-step solve (dfx.ConstantStepSize) needs dt0")
    unknown = sorted(set(sampled) - set(SAMPLED))
    if unknown:
        raise ValueError(f"sampled: {unknown[0]!r} is not one of {', '.join(SAMPLED)}")
    if not sampled:
        sample_dt = None
    sample_ts = None if sample_dt is None else jnp.asarray(time_grid(t0, t1, sample_dt))
    output_ts = jnp.asarray(time_grid(t0, t1, output_dt))
    window = _Window(
        t0,
        t1,
        solver,
        _norm_of_state(stepsize_controller),
        dt0,
        max_steps,
        max_events,
        sample_ts,
        output_ts,
    )
    # An implicit solver's root finder takes its tolerances from the step-size controller,
    # which `diffeqsolve` resolves: such solves stay there.
    implicit = isinstance(solver, dfx.AbstractImplicitSolver)
    if isinstance(adjoint, dfx.ForwardMode) and not progress and not implicit:
        problem = _problem(loop, t0, integrals, tuple(sampled), packed=loop.lanes != ())
        return _simulate_lean(loop, problem, window)
    if loop.lanes != () and loop.has_events:
        raise ValueError(
            "adjoint: a batch with events integrated together needs dfx.ForwardMode() "
            "(and no progress bar)"
        )
    problem = _problem(loop, t0, integrals, tuple(sampled))
    traj = _simulate_diffrax(loop, problem, window, progress, adjoint)
    if loop.lanes == ():
        return traj
    return eqx.tree_at(
        lambda tr: (tr.event_times, tr.num_events, tr.result),
        traj,
        (
            jnp.broadcast_to(traj.event_times, loop.lanes + traj.event_times.shape),
            jnp.broadcast_to(traj.num_events, loop.lanes),
            jax.tree.map(lambda x: jnp.broadcast_to(x, loop.lanes), traj.result),
        ),
    )


def _simulate_lean(loop, problem, window: _Window) -> Trajectory:
    """`simulate` through the integration loop of `robust_adp/engine/_integrate.py`."""
    t0, t1, sample_ts, output_ts = window.t0, window.t1, window.sample_ts, window.output_ts
    grids = []
    if sample_ts is not None:
        grids.append(SaveGrid(sample_ts, lambda t, y: problem.samples(t, y, loop), 8))
    # Only the ends: the initial and final states, without a grid.
    keep_states = output_ts.shape[0] > 2
    if keep_states:
        grids.append(SaveGrid(output_ts, lambda t, y: problem.state(y), 2))
    events = None
    if loop.has_events:
        events = LaneEvents(
            condition=lambda y: loop.event_condition(problem.state(y)),
            apply=lambda y, mask: problem.with_state(y, loop.apply_events(problem.state(y), mask)),
            max_events=window.max_events,
        )
    out = integrate(
        problem.field,
        problem.y0,
        t0,
        t1,
        args=loop,
        solver=window.solver,
        controller=_stopped_on_divergence(window.controller, t1 - t0),
        dt0=window.dt0,
        max_steps=window.max_steps,
        grids=tuple(grids),
        jump_ts=loop.jump_times(),
        events=events,
        lanes=loop.lanes,
    )
    final_state = problem.state(out.final_state)
    y0 = problem.state(problem.y0)
    samples = _with_samples(loop, t0, y0, None if sample_ts is None else out.saved[0])
    if sample_ts is None:
        sample_ts = jnp.zeros((0,))
    if keep_states:
        states = out.saved[-1]
    else:
        states = jax.tree.map(lambda a, b: jnp.stack([a, b]), y0, final_state)

    def lane_result(failed):
        return dfx.RESULTS.where(failed, dfx.RESULTS.max_steps_reached, out.result)

    # A lane past its event limit failed as if it had reached a step limit.
    result = (
        lane_result(out.lane_failed) if loop.lanes == () else jax.vmap(lane_result)(out.lane_failed)
    )
    stats = (out.num_steps, out.num_accepted_steps, out.num_rejected_steps)
    return _trajectory(
        output_ts=output_ts,
        sample_ts=sample_ts,
        samples=samples,
        states=states,
        final_state=final_state,
        event_times=out.event_times,
        num_events=out.num_events,
        stats=stats,
        result=result,
        integrals=out.final_state.integrals,
    )


def _simulate_diffrax(loop, problem, window: _Window, progress, adjoint) -> Trajectory:
    """`simulate` through `diffrax.diffeqsolve`, restarted after each event."""
    t0, t1, solver, dt0 = window.t0, window.t1, window.solver, window.dt0
    max_steps, max_events = window.max_steps, window.max_events
    sample_ts, output_ts = window.sample_ts, window.output_ts
    # Reverse mode (the checkpointed adjoint) gets NaN-safe pullbacks of rejected trial steps.
    # An implicit solver differentiates the vector field forwards (its Newton Jacobian), which
    # a custom VJP does not allow, so it gets the plain vector field.
    reverse_safe = isinstance(adjoint, dfx.RecursiveCheckpointAdjoint) and not isinstance(
        solver, dfx.AbstractImplicitSolver
    )

    def sample_fn(t, y, loop):
        return problem.samples(t, y, loop)

    def save_state(t, y, loop):
        return problem.state(y)

    def field(t, y, loop):
        return problem.field(t, y, loop)

    sample = zero_cotangent_safe(sample_fn) if reverse_safe else sample_fn
    term = dfx.ODETerm(zero_cotangent_safe(field) if reverse_safe else field)
    controller = _clipped_at_jumps(loop, window.controller, t1 - t0)
    y0 = problem.y0
    meter = dfx.TqdmProgressMeter() if progress else dfx.NoProgressMeter()

    def solve(t_start, y_start, event):
        subs = [
            dfx.SubSaveAt(ts=jnp.maximum(output_ts, t_start), fn=save_state),
            dfx.SubSaveAt(t1=True),
        ]
        if sample_ts is not None:
            subs.insert(0, dfx.SubSaveAt(ts=jnp.maximum(sample_ts, t_start), fn=sample))
        return dfx.diffeqsolve(
            term,
            solver,
            t_start,
            t1,
            dt0,
            y_start,
            args=loop,
            saveat=dfx.SaveAt(subs=subs),
            stepsize_controller=controller,
            event=event,
            max_steps=max_steps,
            throw=False,
            progress_meter=meter,
            adjoint=adjoint,
        )

    def outputs(sol):
        """(samples or None, states, final state) of a solve."""
        if sample_ts is None:
            return None, sol.ys[0], sol.ys[1]
        return sol.ys

    y0_state = problem.state(y0)
    if not loop.has_events:
        sol = solve(t0, y0, None)
        samples, states, final = outputs(sol)
        stats = jnp.stack([sol.stats[k] for k in _STAT_KEYS])
        no_events = jnp.full((max_events,), jnp.inf)
        final = jax.tree.map(lambda x: x[-1], final)
        return _trajectory(
            output_ts=output_ts,
            sample_ts=jnp.zeros((0,)) if sample_ts is None else sample_ts,
            samples=_with_samples(loop, t0, y0_state, samples),
            states=states,
            final_state=problem.state(final),
            event_times=no_events,
            num_events=0,
            stats=stats,
            result=sol.result,
            integrals=final.integrals,
        )

    # Bisection within the step that crossed, not Newton: it needs no derivative of the
    # condition and cannot leave the step (Newton stalled on the curved, cheap covariance
    # condition from the step's far end). Conditions cross downwards, so `flip=True`; set
    # rather than detected, because diffrax also runs it for the variants of a vmap that had
    # no event, on `t_next - t`, which has no sign change.
    event = dfx.Event(
        cond_fn=lambda t, y, args, **kwargs: args.event_condition(problem.state(y)),
        root_finder=optx.Bisection(rtol=1e-10, atol=1e-12, flip=True),
        direction=False,
    )
    # The accumulators of the segment loop: one sample and one state per grid point (from a
    # single evaluation; tracing a whole solve for its output shapes doubled the tracing).
    one_sample = jax.eval_shape(lambda: problem.samples(t0, y0, loop))

    def empty(one, count):
        return jax.tree.map(lambda s: jnp.zeros((count,) + s.shape, s.dtype), one)

    def merge(acc, new, ts, t_start):
        keep = ts >= t_start

        def pick(a, b):
            mask = keep.reshape((-1,) + (1,) * (a.ndim - 1))
            return jnp.where(mask, b, a)

        return jax.tree.map(pick, acc, new)

    def cond(carry: _SegmentCarry):
        running = (carry.t_start < t1) & (carry.result == dfx.RESULTS.successful)
        return running & (carry.num_events < max_events)

    def body(carry: _SegmentCarry) -> _SegmentCarry:
        sol = solve(carry.t_start, carry.state, event)
        new_samples, new_states, final = outputs(sol)
        t_end = sol.ts[-1][-1]
        y_end = jax.tree.map(lambda x: x[-1], final)
        fired = sol.event_mask & (t_end < t1)
        jumped = problem.with_state(y_end, loop.apply_event(problem.state(y_end)))
        y_next = jax.tree.map(lambda a, b: jnp.where(fired, a, b), jumped, y_end)
        slot = jnp.arange(max_events) == carry.num_events
        # An event is a successful end of this segment.
        result = dfx.RESULTS.where(
            sol.result == dfx.RESULTS.event_occurred, dfx.RESULTS.successful, sol.result
        )
        samples = carry.samples
        if sample_ts is not None:
            samples = merge(carry.samples, new_samples, sample_ts, carry.t_start)
        return _SegmentCarry(
            t_start=jnp.where(fired, t_end, jnp.asarray(t1, t_end.dtype)),
            state=y_next,
            samples=samples,
            states=merge(carry.states, new_states, output_ts, carry.t_start),
            event_times=jnp.where(fired & slot, t_end, carry.event_times),
            num_events=carry.num_events + fired.astype(jnp.int32),
            stats=carry.stats + jnp.stack([sol.stats[k] for k in _STAT_KEYS]),
            result=result,
        )

    init = _SegmentCarry(
        t_start=jnp.asarray(t0, dtype=output_ts.dtype),
        state=y0,
        samples=None if sample_ts is None else empty(one_sample, sample_ts.shape[0]),
        states=empty(problem.state(y0), output_ts.shape[0]),
        event_times=jnp.full((max_events,), jnp.inf, dtype=output_ts.dtype),
        num_events=jnp.zeros((), dtype=jnp.int32),
        stats=jnp.zeros((3,), dtype=jnp.int32),
        result=dfx.RESULTS.successful,
    )
    # Reverse mode needs a checkpointed loop (one checkpoint per segment is cheap: segments are
    # few); `lax` keeps forward mode (`dfx.ForwardMode`) working.
    reverse = isinstance(adjoint, dfx.RecursiveCheckpointAdjoint)
    out = eqxi.while_loop(
        cond,
        body,
        init,
        max_steps=max_events + 1,
        kind="checkpointed" if reverse else "lax",
    )
    # Stopping on the event limit short of t1 is a failure, reported like a step limit.
    result = dfx.RESULTS.where(out.t_start < t1, dfx.RESULTS.max_steps_reached, out.result)
    return _trajectory(
        output_ts=output_ts,
        sample_ts=jnp.zeros((0,)) if sample_ts is None else sample_ts,
        samples=_with_samples(loop, t0, y0_state, out.samples),
        states=out.states,
        final_state=problem.state(out.state),
        event_times=out.event_times,
        num_events=out.num_events,
        stats=out.stats,
        result=result,
        integrals=out.state.integrals,
    )
