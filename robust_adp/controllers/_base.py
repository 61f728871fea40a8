import abc

import equinox as eqx
import jax.numpy as jnp

from .._custom_types import Array, PyTree, ScalarLike


class AbstractRobustController(eqx.Module):
    """A robust term added to the plant input, e.g. a RISE estimate of `f + d`.

    `init(e0)` builds the controller state from the initial feedback error; `__call__` returns
    the plant-frame term and the state derivative.
    """

    @abc.abstractmethod
    def init(self, feedback0: Array) -> PyTree:
        """Initial controller state."""

    @abc.abstractmethod
    def __call__(self, t: ScalarLike, feedback: Array, state: PyTree) -> tuple[Array, PyTree]:
        """`(term, d state/dt)`."""


class NoRobustControl(AbstractRobustController):
    """Contributes nothing (the null object for loops without a robust term)."""

    def init(self, feedback0):
        return None

    def __call__(self, t, feedback, state):
        return jnp.zeros_like(feedback), None


def sign(x: Array, width: Array) -> Array:
    """`sgn(x)` when `width == 0`, otherwise the smooth `tanh(x / width)`.

    The exact sign has zero derivative, so gradients with respect to gains need the smooth one.
    """
    safe_width = jnp.where(width > 0, width, 1.0)
    return jnp.where(width > 0, jnp.tanh(x / safe_width), jnp.sign(x))
