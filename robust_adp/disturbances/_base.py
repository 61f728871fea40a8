import abc

import equinox as eqx

from .._custom_types import Array, PyTree, ScalarLike


class AbstractDisturbance(eqx.Module):
    """External disturbance `d(t, x)`; the plant decides how it enters."""

    @abc.abstractmethod
    def __call__(self, t: ScalarLike, plant_state: PyTree) -> Array:
        """Disturbance at time `t` and plant state `x`."""
