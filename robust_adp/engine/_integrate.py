"""The integration loop of `simulate` where nothing is reverse-differentiated: one `lax` loop
over a diffrax solver's steps and step-size controller, with the saving, jump clipping and
events written for what a closed loop needs.

`diffrax.diffeqsolve` keeps general machinery in every step (save buffers of every kind,
event handling that ends the solve, a progress meter, checkpointed loops); here each step is
the solver's step, the controller's decision, the grids that fall inside the step, and, for
a loop with events, its condition at the step's end. An event is located inside the step
that crossed and applied there, and the loop goes on from it in the same solve: so a batch
of loops integrated with common steps stops at the earliest crossing among its lanes,
applies the jump to the lanes that crossed, and continues (`LockstepBatch`).
"""

from collections.abc import Callable

import diffrax as dfx
import equinox as eqx
import equinox.internal as eqxi
import jax
import jax.numpy as jnp
import numpy as np

from .._custom_types import Array, PyTree


class SaveGrid(eqx.Module):
    """Times at which `fn(t, y)` is saved (increasing, within the time window), from the
    dense output of the steps, `chunk` points per step at most: a step ends at the
    `chunk`-th grid point ahead of it if it would pass it."""

    ts: Array
    fn: Callable = eqx.field(static=True)
    chunk: int = eqx.field(static=True, default=8)


class LaneEvents(eqx.Module):
    """The discrete events of a loop whose state may hold several lanes (the variants of a
    lockstep batch, or one).

    - `condition(y)`: one value per lane (shape `()` for one loop); a lane's event fires
      where its value crosses zero downwards.
    - `apply(y, mask)`: the state after the events of the lanes where `mask`.
    - `max_events`: the most events one lane may apply; one more fails that lane.
    """

    condition: Callable = eqx.field(static=True)
    apply: Callable = eqx.field(static=True)
    max_events: int = eqx.field(static=True)


class Integration(eqx.Module):
    """What `integrate` returns: the saved values of each grid (stacked along the grid),
    the final state, per lane the event times (padded with `inf`), counts and whether
    the lane failed (more than `max_events`), the step statistics and diffrax's result
    code of the solve."""

    saved: tuple
    final_state: PyTree
    event_times: Array
    num_events: Array
    lane_failed: Array
    num_steps: Array
    num_accepted_steps: Array
    num_rejected_steps: Array
    result: dfx.RESULTS


class _Carry(eqx.Module):
    t: Array
    t_next: Array
    y: PyTree
    solver_state: PyTree
    controller_state: PyTree
    made_jump: Array
    result: dfx.RESULTS
    num_steps: Array
    num_accepted_steps: Array
    num_rejected_steps: Array
    saved: tuple
    save_index: tuple
    event_value: Array | None
    event_times: Array | None
    num_events: Array | None
    lane_failed: Array | None


def _forward_solver(solver: dfx.AbstractSolver) -> dfx.AbstractSolver:
    """`solver` with its stage loop a plain `lax` loop, as `dfx.ForwardMode` sets it."""
    if isinstance(solver, dfx.AbstractRungeKutta) and solver.scan_kind is None:
        return eqx.tree_at(lambda s: s.scan_kind, solver, "lax", is_leaf=lambda x: x is None)
    return solver


def _where(pred, a, b):
    return jax.tree.map(lambda x, y: jnp.where(pred, x, y), a, b)


def _clip_floor(t1: float) -> float:
    """`t1` less 100 ULP: a proposed step ending past it ends at `t1` (as in diffrax)."""
    floor = np.float64(t1)
    for _ in range(100):
        floor = np.nextafter(floor, -np.inf)
    return float(floor)


def _initial_buffer(ts, fn, t0, y0):
    """A grid's buffer with its points at `t0` saved from `y0`, and the next index."""
    first = fn(ts[0], y0)
    at_start = ts <= t0

    def leaf(x):
        rows = jnp.broadcast_to(x, (ts.shape[0],) + jnp.shape(x))
        mask = at_start.reshape((-1,) + (1,) * jnp.ndim(x))
        return jnp.where(mask, rows, jnp.zeros_like(rows))

    return jax.tree.map(leaf, first), jnp.sum(at_start).astype(jnp.int32)


def integrate(
    vector_field: Callable,
    y0: PyTree,
    t0: float,
    t1: float,
    *,
    args,
    solver: dfx.AbstractSolver,
    controller: dfx.AbstractStepSizeController,
    dt0: float | None,
    max_steps: int,
    grids: tuple[SaveGrid, ...] = (),
    jump_ts: Array | None = None,
    events: LaneEvents | None = None,
    lanes: tuple[int, ...] = (),
    bisection_rtol: float = 1e-10,
    bisection_atol: float = 1e-12,
) -> Integration:
    """Integrate `y' = vector_field(t, y, args)` from `t0` to `t1`.

    The steps are `solver`'s under `controller` (any diffrax step-size controller); an
    adaptive step ends just before each of `jump_ts` and the next starts just after it
    (with the first-same-as-last derivative evaluated again), as diffrax's
    `ClipStepSizeController` does. Each grid is saved from the step's dense output as the
    steps pass its times. With `events`, the condition is evaluated at the end of every
    accepted step; where a lane's value crossed zero downwards, the earliest crossing among
    the lanes in that step is located by bisection on the dense output (to
    `bisection_atol + bisection_rtol |t|`) and refined by one Newton step (so that the event
    time has the derivative the implicit function theorem gives it in forward mode); the
    state there is taken from the dense output, the lanes whose condition has crossed by
    then are jumped (`events.apply`), and the next step starts from it. `lanes` is the
    shape of the conditions (`()` for one loop).

    Forward-mode differentiable (plain `lax` loops); failures are reported in `result`,
    never raised.
    """
    solver = _forward_solver(solver)
    terms = dfx.ODETerm(vector_field)
    dtype = jnp.result_type(float)
    t0_ = jnp.asarray(t0, dtype)
    t1_ = jnp.asarray(t1, dtype)
    floor = jnp.asarray(_clip_floor(t1), dtype)
    adaptive = isinstance(controller, dfx.AbstractAdaptiveStepSizeController)
    if jump_ts is None or not adaptive:
        jumps = jnp.full((1,), jnp.inf, dtype)
    else:
        jumps = jnp.concatenate(
            [jnp.sort(jnp.asarray(jump_ts, dtype).reshape(-1)), jnp.full((1,), jnp.inf, dtype)]
        )
        jumps = jax.lax.stop_gradient(jumps)

    def next_jump(t):
        return jumps[jnp.searchsorted(jumps, t, side="right")]

    def bump(t):
        """Past a jump the previous step ended just before (or at)."""
        after = eqxi.nextafter(t)
        before_jump = jnp.any(after == jumps)
        at_jump = jnp.any(t == jumps)
        t = jnp.where(before_jump, eqxi.nextafter(after), t)
        t = jnp.where(at_jump, after, t)
        return t, before_jump | at_jump

    def clip(t_start, t_end, keep):
        """`t_end` short of the next jump, and at `t1` when within 100 ULP of it."""
        t_end = jnp.minimum(t_end, eqxi.prevbefore(next_jump(t_start)))
        t_end = jnp.maximum(t_end, eqxi.nextafter(t_start))
        to_end = jnp.where(keep, t1_, t_start + 0.5 * (t1_ - t_start))
        return jnp.where(t_end > floor, to_end, t_end)

    def save(grid, buffer, index, interpolation, keep, t_end):
        """The grid's points in the step, up to `t_end`, from its dense output: one block
        of `chunk` rows evaluated together and written in place (no loop: a loop writing
        into the grid's buffer inside the step loop cost more than the step itself)."""
        ts = jnp.asarray(grid.ts, dtype)
        size = min(grid.chunk, ts.shape[0])
        start = jnp.minimum(index, ts.shape[0] - size)
        rows = start + jnp.arange(size)
        times = ts[rows]
        inside = keep & (rows >= index) & (times <= t_end)

        def evaluate():
            return jax.vmap(lambda t: grid.fn(t, interpolation.evaluate(t)))(times)

        def block(v, b):
            # `b` is the loop's buffer (written in place, also under `vmap`); the rows
            # outside the step get their own values back.
            mask = inside.reshape((-1,) + (1,) * (v.ndim - 1))
            return b.at[rows].set(jnp.where(mask, v, b[rows]))

        # Most steps of a fine grid hold a point; a step without one skips the evaluation
        # (on one loop; under `vmap` both branches run).
        shapes = jax.eval_shape(evaluate)
        values = jax.lax.cond(
            jnp.any(inside),
            evaluate,
            lambda: jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes),
        )
        # Over the values' leaves: each meets its buffer, whole.
        buffer = jax.tree.map(block, values, buffer)
        return index + jnp.sum(inside).astype(jnp.int32), buffer

    def cap(t_start, t_end, indices):
        """`t_end` no further than each grid's `chunk`-th point ahead of `t_start`."""
        for grid, index in zip(grids, indices, strict=True):
            ts = jnp.asarray(grid.ts, dtype)
            ahead = jnp.minimum(index + min(grid.chunk, ts.shape[0]) - 1, ts.shape[0] - 1)
            t_end = jnp.where(index < ts.shape[0], jnp.minimum(t_end, ts[ahead]), t_end)
        return t_end

    error_order = solver.error_order(terms)
    if dt0 is not None:
        dt0 = jnp.asarray(dt0, dtype)
    t_first, controller_state = controller.init(
        terms, t0_, t1_, y0, dt0, args, solver.func, error_order
    )
    # Each grid's buffer, with its points at t0 saved from y0.
    saved, save_index = [], []
    for grid in grids:
        buffer, index = _initial_buffer(jnp.asarray(grid.ts, dtype), grid.fn, t0_, y0)
        saved.append(buffer)
        save_index.append(index)

    t_first = jnp.minimum(clip(t0_, cap(t0_, t_first, save_index), True), t1_)
    solver_state = solver.init(terms, t0_, t_first, y0, args)

    if events is not None:
        event_value = events.condition(y0)
        event_times = jnp.full(lanes + (events.max_events,), jnp.inf, dtype)
        num_events = jnp.zeros(lanes, jnp.int32)
        lane_failed = jnp.zeros(lanes, bool)
    else:
        event_value = event_times = num_events = lane_failed = None

    init = _Carry(
        t=t0_,
        t_next=t_first,
        y=y0,
        solver_state=solver_state,
        controller_state=controller_state,
        made_jump=jnp.array(False),
        result=dfx.RESULTS.successful,
        num_steps=jnp.array(0, jnp.int32),
        num_accepted_steps=jnp.array(0, jnp.int32),
        num_rejected_steps=jnp.array(0, jnp.int32),
        saved=tuple(saved),
        save_index=tuple(save_index),
        event_value=event_value,
        event_times=event_times,
        num_events=num_events,
        lane_failed=lane_failed,
    )

    def cond(c: _Carry):
        running = (c.t < t1_) & (c.result == dfx.RESULTS.successful)
        if events is not None and lanes == ():
            running = running & ~c.lane_failed
        return running & (c.num_steps < max_steps)

    def locate(c: _Carry, interpolation, crossed):
        """The earliest crossing in the step, the state there (jumped where it crossed),
        the lanes that jump, and their conditions after it."""

        def earliest(t):
            values = events.condition(interpolation.evaluate(t))
            return jnp.min(jnp.where(crossed, values, jnp.inf))

        # Under `vmap` this runs for every loop of the batch at every step (`lax.cond`
        # becomes a select): one where nothing crossed takes no bisection step.
        fired = jnp.any(crossed)

        def bisect_cond(bracket):
            lo, hi = bracket
            return fired & (hi - lo > bisection_atol + bisection_rtol * jnp.abs(hi))

        def bisect_body(bracket):
            lo, hi = bracket
            mid = lo + 0.5 * (hi - lo)
            below = earliest(mid) <= 0
            return jnp.where(below, lo, mid), jnp.where(below, mid, hi)

        bracket = (jax.lax.stop_gradient(c.t), jax.lax.stop_gradient(c.t_next))
        _, hi = jax.lax.while_loop(bisect_cond, bisect_body, bracket)
        hi = jax.lax.stop_gradient(hi)
        jumping = crossed & (events.condition(interpolation.evaluate(hi)) <= 0)
        # One Newton step from the bracket's end: its value is the crossing to within the
        # bisection's tolerance, and its derivative, -(d value / d parameters) / (d value /
        # dt), is the one the implicit function theorem gives the crossing time.
        value_hi, slope = jax.jvp(earliest, (hi,), (jnp.ones_like(hi),))
        slope = jax.lax.stop_gradient(slope)
        falling = slope < 0
        newton = jnp.where(falling, value_hi / jnp.where(falling, slope, -1.0), 0.0)
        t_event = jnp.clip(hi - newton, c.t, c.t_next)
        y_event = events.apply(interpolation.evaluate(t_event), jumping)
        return t_event, y_event, jumping, events.condition(y_event)

    def body(c: _Carry) -> _Carry:
        y1, y_error, dense_info, solver_state, solver_result = solver.step(
            terms, c.t, c.t_next, c.y, args, c.solver_state, c.made_jump
        )
        y_error = jax.tree.map(lambda e: jnp.where(jnp.isnan(e), jnp.inf, e), y_error)
        keep, next_t0, next_t1, _, controller_state, controller_result = controller.adapt_step_size(
            c.t, c.t_next, c.y, y1, args, y_error, error_order, c.controller_state
        )
        keep = jnp.asarray(keep)  # a constant step size keeps every step: a Python True
        dt = next_t1 - next_t0
        interpolation = solver.interpolation_cls(t0=c.t, t1=c.t_next, **dense_info)
        t_end, y_new, fired = c.t_next, y1, jnp.array(False)
        event_value, event_times, num_events, lane_failed = (
            c.event_value,
            c.event_times,
            c.num_events,
            c.lane_failed,
        )
        if events is not None:
            value = events.condition(y1)
            crossed = keep & (c.event_value > 0) & (value <= 0) & ~c.lane_failed
            fired = jnp.any(crossed)
            t_end, y_new, jumping, value = jax.lax.cond(
                fired,
                lambda: locate(c, interpolation, crossed),
                lambda: (c.t_next, y1, jnp.zeros(lanes, bool), value),
            )
            over = jumping & (c.num_events >= events.max_events)
            applied = jumping & ~over
            slot = jnp.minimum(c.num_events, events.max_events - 1)
            index = slot if lanes == () else (jnp.arange(lanes[0]), slot)
            event_times = event_times.at[index].set(
                jnp.where(applied, t_end, event_times[index]), pred=fired
            )
            num_events = c.num_events + applied.astype(jnp.int32)
            lane_failed = c.lane_failed | over
            event_value = jnp.where(keep, value, c.event_value)
        saved, save_index = [], []
        for grid, buffer, index in zip(grids, c.saved, c.save_index, strict=True):
            index, buffer = save(grid, buffer, index, interpolation, keep, t_end)
            saved.append(buffer)
            save_index.append(index)
        y = _where(keep, y_new, c.y)
        solver_state = _where(keep, solver_state, c.solver_state)
        t_start, past_jump = bump(jnp.where(keep, t_end, c.t))
        t_start = jnp.minimum(t_start, t1_)
        t_next = clip(t_start, cap(t_start, t_start + dt, save_index), keep)
        made_jump = jnp.where(keep, fired | past_jump, c.made_jump)
        solver_result = dfx.RESULTS.where(keep, solver_result, dfx.RESULTS.successful)
        result = dfx.RESULTS.where(c.result == dfx.RESULTS.successful, solver_result, c.result)
        result = dfx.RESULTS.where(result == dfx.RESULTS.successful, controller_result, result)
        return _Carry(
            t=t_start,
            t_next=t_next,
            y=y,
            solver_state=solver_state,
            controller_state=controller_state,
            made_jump=made_jump,
            result=result,
            num_steps=c.num_steps + 1,
            num_accepted_steps=c.num_accepted_steps + keep.astype(jnp.int32),
            num_rejected_steps=c.num_rejected_steps + (~keep).astype(jnp.int32),
            saved=tuple(saved),
            save_index=tuple(save_index),
            event_value=event_value,
            event_times=event_times,
            num_events=num_events,
            lane_failed=lane_failed,
        )

    # The saved grids and event times are written in place (at most once per entry).
    if grids and events is not None:
        buffers = lambda c: (c.saved, c.event_times)  # noqa: E731
    elif grids:
        buffers = lambda c: c.saved  # noqa: E731
    elif events is not None:
        buffers = lambda c: c.event_times  # noqa: E731
    else:
        buffers = None
    out = eqxi.while_loop(cond, body, init, buffers=buffers, kind="lax")
    result = dfx.RESULTS.where(
        (out.t < t1_) & (out.result == dfx.RESULTS.successful),
        dfx.RESULTS.max_steps_reached,
        out.result,
    )
    if events is None:
        event_times = jnp.full(lanes + (0,), jnp.inf, dtype)
        num_events = jnp.zeros(lanes, jnp.int32)
        lane_failed = jnp.zeros(lanes, bool)
    else:
        event_times, num_events, lane_failed = out.event_times, out.num_events, out.lane_failed
    return Integration(
        saved=out.saved,
        final_state=out.y,
        event_times=event_times,
        num_events=num_events,
        lane_failed=lane_failed,
        num_steps=out.num_steps,
        num_accepted_steps=out.num_accepted_steps,
        num_rejected_steps=out.num_rejected_steps,
        result=result,
    )
