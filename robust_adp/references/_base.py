import abc

import equinox as eqx

from .._custom_types import Array
from .._observables import Observable


class ReferenceSignals(eqx.Module):
    """The reference and its first two time derivatives, as functions of its state."""

    position: Array
    velocity: Array
    acceleration: Array


class AbstractReference(eqx.Module):
    """An autonomous reference generator `z' = h(z)`, `q_ref = position(z)`.

    Autonomy is what lets the learner work on the augmented state `X = [errors, z]`.

    Thesis: Section 3.2.1 (`q_ref' = f_ref(q_ref)`), Assumption 4.1 (4.5).
    """

    @abc.abstractmethod
    def init(self) -> Array:
        """Initial generator state."""

    @abc.abstractmethod
    def vector_field(self, state: Array) -> Array:
        """`h(z)`."""

    @abc.abstractmethod
    def signals(self, state: Array) -> ReferenceSignals:
        """Position, velocity and acceleration of the reference at generator state `z`."""

    def observables(self, tracked: Observable | None) -> dict[str, Observable]:
        """What the generator state (`"state"`) and the reference position (`"position"`)
        are, given the plant coordinate the position is compared with (`tracked`; None
        where there is none)."""
        return {
            "state": Observable("reference generator state", None, "z"),
            "position": reference_position(tracked),
        }


def reference_position(tracked: Observable | None) -> Observable:
    """The reference for the plant coordinate `tracked`: `q1` is followed by `q1_ref`."""
    if tracked is None:
        return Observable("reference position", None, "r")
    return tracked.derived(f"reference {tracked.long_name}", "{}_ref")
