import abc

import equinox as eqx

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
