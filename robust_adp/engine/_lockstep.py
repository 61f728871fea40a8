import functools

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
from jax.tree_util import tree_leaves

from .._abstract_closed_loop import AbstractClosedLoop, Samples
from .._closed_loop import ClosedLoop, ClosedLoopState
from .._custom_types import Array, ScalarLike
from ._simulate import AbstractWrappedController, Trajectory, _NormOfState, simulate


def _lanes_finite(tree) -> Array:
    """Per variant (leading axis): are all its entries finite?"""
    leaves = [jnp.all(jnp.isfinite(x.reshape(x.shape[0], -1)), axis=1) for x in tree_leaves(tree)]
    return functools.reduce(jnp.logical_and, leaves)


def _where_lanes(mask, value, tree):
    def leaf(x):
        return jnp.where(mask.reshape((-1,) + (1,) * (x.ndim - 1)), value, x)

    return jax.tree.map(leaf, tree)


def _lane_rms(error) -> Array:
    """The RMS norm of each variant's entries of a batched pytree (leading axis = variant)."""
    leaves = [x.reshape(x.shape[0], -1) for x in tree_leaves(error)]
    size = sum(x.shape[1] for x in leaves)
    return jnp.sqrt(sum(jnp.sum(x**2, axis=1) for x in leaves) / size)


def _batch_size(loops) -> int:
    return jax.tree.leaves(eqx.filter(loops, eqx.is_array))[0].shape[0]


def lane_max_rms_norm(error) -> Array:
    """The largest per-variant RMS norm of a batched error pytree (leading axis = variant).
    Not finite if any variant's is not (the step is then rejected)."""
    return jnp.max(_lane_rms(error))


def _finite_lanes_max_rms_norm(error) -> Array:
    """`lane_max_rms_norm` over the variants whose error is finite (for the first step's
    size only, so that a variant that is not finite from the start does not set it)."""
    lanes = _lane_rms(error)
    return jnp.max(jnp.where(jnp.isfinite(lanes), lanes, 0.0))


class LockstepController(AbstractWrappedController):
    """A PID controller for a batch that shares its steps: a step is accepted only if every
    live variant's own error norm is within tolerance.

    A variant is dead, and left out of the step-size control from then on, once its state is
    not finite, or when its trial step is not finite even at a step of `dead_dt` or less;
    above that, a non-finite trial is an infinite error, so the step is rejected and shrunk
    as diffrax does for a failed step. So a stiff variant gets the small steps it needs
    (slowing its batch, which the sweep engine handles), and a diverged one is reported
    non-finite without stalling the others.

    **Arguments:**

    - `controller`: the `dfx.PIDController` (its norm: `lane_max_rms_norm`).
    - `dead_dt`: the step below which a non-finite trial marks its variant dead.
    """

    controller: dfx.PIDController
    dead_dt: float = eqx.field(static=True)

    def init(self, terms, t0, t1, y0, dt0, args, func, error_order):
        norm = _finite_lanes_max_rms_norm
        if isinstance(self.controller.norm, _NormOfState):  # of the state, not the integrals
            norm = _NormOfState(norm)
        guess = eqx.tree_at(lambda c: c.norm, self.controller, norm)
        return guess.init(terms, t0, t1, y0, dt0, args, func, error_order)

    def adapt_step_size(
        self, t0, t1, y0, y1_candidate, args, y_error, error_order, controller_state
    ):
        trial_finite = _lanes_finite(y1_candidate) & _lanes_finite(y_error)
        dead = ~_lanes_finite(y0) | (~trial_finite & (t1 - t0 <= self.dead_dt))
        failed = ~trial_finite & ~dead
        y_error = _where_lanes(failed, jnp.inf, _where_lanes(dead, 0.0, y_error))
        y0 = _where_lanes(dead, 0.0, y0)
        y1_candidate = _where_lanes(dead | failed, 0.0, y1_candidate)
        return self.controller.adapt_step_size(
            t0, t1, y0, y1_candidate, args, y_error, error_order, controller_state
        )


class LockstepBatch(AbstractClosedLoop):
    """A batch of closed loops of one structure, integrated as one ODE with a common step.

    `vmap` of a whole adaptive solve gives every variant its own steps; on a CPU the
    solver's per-step work (step-size control, interpolation, loop bookkeeping, and the
    selects that keep finished variants in place) is then paid per variant and costs more
    than the vector field (`benchmarks/step_cost.py`). Here the variants share their steps:
    the vector field is vmapped inside one solve, and the step is accepted only when every
    variant's own error norm is within tolerance (`LockstepController`), so every variant's
    local error is controlled as when alone, and the per-step work is paid once per batch. Its
    global error is of the same order but not always smaller: the step sequence differs
    (benchmarks/RESULTS.md compares both on the arm's 35 s sweep).

    Similar variants need similar steps, so little is lost; a variant that needs many more
    steps than the others (a stiff or diverging one) slows the whole batch. A failing variant
    also leaves its mark: one left out as non-finite first shrank the common steps, which
    changes the others' values at the level of the solver's error, and it is reported
    non-finite where on its own steps it would reach the step limit. So the sweep engine reruns
    any batch with a variant that is not ok as per-variant solves.

    Events (covariance resets) are each variant's own: the batch's steps stop at the earliest
    crossing among its variants, the variants whose condition has crossed there jump, the
    others go on unchanged, and the solve continues from there (`simulate` with
    `dfx.ForwardMode()`, whose integration loop locates events inside the step).

    **Arguments:**

    - `loops`: a `ClosedLoop` whose array leaves are stacked along a leading variant axis.
    """

    loops: ClosedLoop

    @property
    def has_events(self) -> bool:
        return self.loops.has_events

    @property
    def lanes(self) -> tuple[int, ...]:
        return (_batch_size(self.loops),)

    def init(self) -> ClosedLoopState:
        return eqx.filter_vmap(lambda loop: loop.init())(self.loops)

    def vector_field(self, t: ScalarLike, state: ClosedLoopState, args=None) -> ClosedLoopState:
        return eqx.filter_vmap(lambda loop, y: loop.vector_field(t, y))(self.loops, state)

    def samples(self, t: ScalarLike, state: ClosedLoopState) -> Samples:
        return eqx.filter_vmap(lambda loop, y: loop.samples(t, y))(self.loops, state)

    def vector_field_with_integrands(self, t: ScalarLike, state: ClosedLoopState):
        return eqx.filter_vmap(lambda loop, y: loop.vector_field_with_integrands(t, y))(
            self.loops, state
        )

    def event_condition(self, state: ClosedLoopState) -> Array:
        """Each variant's event condition (one per variant)."""
        return eqx.filter_vmap(lambda loop, y: loop.event_condition(y))(self.loops, state)

    def apply_event(self, state: ClosedLoopState) -> ClosedLoopState:
        return eqx.filter_vmap(lambda loop, y: loop.apply_event(y))(self.loops, state)

    def apply_events(self, state: ClosedLoopState, mask: Array) -> ClosedLoopState:
        return eqx.filter_vmap(lambda loop, y, m: loop.apply_events(y, m))(self.loops, state, mask)

    def jump_times(self) -> Array:
        """Every variant's jump times, sorted (the common steps stop at each of them)."""
        times = eqx.filter_vmap(lambda loop: loop.jump_times())(self.loops)
        return jnp.sort(times.reshape(-1))


def simulate_lockstep(
    loops: ClosedLoop,
    t1: float,
    *,
    stepsize_controller: dfx.AbstractStepSizeController = dfx.PIDController(rtol=1e-6, atol=1e-6),
    **kwargs,
) -> Trajectory:
    """`simulate` for a stacked batch of loops, integrated in lockstep (`LockstepBatch`).

    Takes `simulate`'s keywords and returns what `jax.vmap(simulate)` would: a `Trajectory`
    whose every leaf has the variant axis first. The step statistics are the batch's,
    repeated for each variant, and so is a failure of the batch's solve (a step limit fails
    the whole batch); the events, their limit (`max_events` per variant) and the integrals
    are each variant's own. A `dfx.PIDController` becomes a `LockstepController` with its
    tolerances (each variant's error controlled); a `dfx.ConstantStepSize` is used as it is.
    Loops with events need `adjoint=dfx.ForwardMode()` (`simulate`).
    """
    batch = LockstepBatch(loops)
    span = t1 - kwargs.get("t0", 0.0)
    if isinstance(stepsize_controller, dfx.PIDController):
        pid = eqx.tree_at(lambda c: c.norm, stepsize_controller, lane_max_rms_norm)
        stepsize_controller = LockstepController(pid, dead_dt=1e-12 * span)
    elif not isinstance(stepsize_controller, dfx.ConstantStepSize):
        raise ValueError(
            "stepsize_controller: a lockstep batch takes a dfx.PIDController or a "
            f"dfx.ConstantStepSize, got {type(stepsize_controller).__name__}"
        )
    traj = simulate(batch, t1, stepsize_controller=stepsize_controller, **kwargs)
    size = _batch_size(loops)

    def variant_first(x):
        return jnp.moveaxis(x, 1, 0)

    def repeated(x):
        return jnp.broadcast_to(x, (size,) + jnp.shape(x))

    return Trajectory(
        ts=repeated(traj.ts),
        states=jax.tree.map(variant_first, traj.states),
        sample_ts=repeated(traj.sample_ts),
        tracking_error=variant_first(traj.tracking_error),
        plant_input=variant_first(traj.plant_input),
        estimation_error=variant_first(traj.estimation_error),
        final_state=traj.final_state,
        event_times=traj.event_times,
        num_events=traj.num_events,
        num_steps=repeated(traj.num_steps),
        num_accepted_steps=repeated(traj.num_accepted_steps),
        num_rejected_steps=repeated(traj.num_rejected_steps),
        result=traj.result,
        integrals=traj.integrals,
    )
