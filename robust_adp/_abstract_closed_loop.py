import abc

import equinox as eqx
import jax
import jax.numpy as jnp

from ._custom_types import Array, PyTree, ScalarLike


class Samples(eqx.Module):
    """What the metrics are computed from, at one instant.

    - `tracking_error`: the error the metrics report (`e1` for the arm, `e_eta` for the vessel).
    - `plant_input`: the input the plant receives (`tau`).
    - `estimation_error`: the observer's `Delta - Delta_hat` (zeros without an observer).

    Thesis: the samples of (3.44)-(3.45).
    """

    tracking_error: Array
    plant_input: Array
    estimation_error: Array


class MetricIntegrands(eqx.Module):
    """What the integral forms of the RMSE (3.44) and the energy (3.45) integrate, at one
    instant: the squared tracking error and the absolute plant input, per component (or,
    integrated over a run, their integrals)."""

    squared_tracking_error: Array
    absolute_plant_input: Array


class AbstractClosedLoop(eqx.Module):
    """What `simulate` integrates: an initial state, a vector field, the samples the metrics
    use, and the loop's discontinuities (discrete events and jump times).

    `ClosedLoop` composes components into one; `LockstepBatch` integrates a batch of them
    with common steps. A loop with `has_events` declares an event condition (an event fires
    where it crosses zero downwards) and the jump applied there; `simulate` locates the event
    by root finding and restarts the solve after the jump.
    """

    @abc.abstractmethod
    def init(self) -> PyTree:
        """The state at the initial time."""

    @abc.abstractmethod
    def vector_field(self, t: ScalarLike, state: PyTree, args=None) -> PyTree:
        """The right-hand side, in diffrax's `(t, y, args)` convention."""

    @abc.abstractmethod
    def samples(self, t: ScalarLike, state: PyTree) -> Samples:
        """The metric samples at `(t, state)`."""

    @property
    @abc.abstractmethod
    def has_events(self) -> bool:
        """Whether `event_condition`/`apply_event` are in use."""

    @abc.abstractmethod
    def event_condition(self, state: PyTree) -> Array:
        """Event function of the state (an event fires on a downward zero crossing)."""

    @abc.abstractmethod
    def apply_event(self, state: PyTree) -> PyTree:
        """The state after an event."""

    @abc.abstractmethod
    def jump_times(self) -> Array:
        """Times at which the vector field is discontinuous (declared to adaptive solvers)."""

    @property
    def lanes(self) -> tuple[int, ...]:
        """The shape of `event_condition`'s value: `()` for one loop, `(n,)` for a batch of
        `n` integrated together, each with its own events."""
        return ()

    def apply_events(self, state: PyTree, mask: Array) -> PyTree:
        """The state after the events of the lanes where `mask` (of shape `lanes`)."""
        jumped = self.apply_event(state)
        return jax.tree.map(lambda a, b: jnp.where(mask, a, b), jumped, state)

    def vector_field_with_integrands(
        self, t: ScalarLike, state: PyTree
    ) -> tuple[PyTree, MetricIntegrands]:
        """The vector field and the metrics' integrands at `(t, state)` (one evaluation of
        the loop where it can; here the vector field and the samples)."""
        samples = self.samples(t, state)
        integrands = MetricIntegrands(
            squared_tracking_error=samples.tracking_error**2,
            absolute_plant_input=jnp.abs(samples.plant_input),
        )
        return self.vector_field(t, state), integrands
