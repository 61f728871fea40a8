import abc

import equinox as eqx

from .._custom_types import Array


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
