import abc

import equinox as eqx
import jax.numpy as jnp

from .._custom_types import Array, PyTree, ScalarLike
from ..plants import AbstractPlant
from ..references import ReferenceSignals


def real_array(value) -> Array:
    """`value` as an array of the default float type (so `vmap`, `grad` and sweeps see an
    integer-valued gain as a real leaf)."""
    return jnp.asarray(value, dtype=jnp.result_type(float))


class ControllerInputs(eqx.Module):
    """What a controller sees at one instant.

    - `feedback`: the error system's feedback error (`s` for the arm, `e_nu` for the vessel;
      zeros for a regulator).
    - `plant_state`: the true plant's state (a `MechanicalState` for Euler-Lagrange plants).
    - `reference`: the reference position and its first two derivatives.
    - `model`: the nominal plant (the loop's `model`), for model-based laws.
    """

    feedback: Array
    plant_state: PyTree
    reference: ReferenceSignals
    model: AbstractPlant


class AbstractRobustController(eqx.Module):
    """A term added to the plant input: a robust estimate of `f + d` (RISE), or a whole
    baseline law (PD, computed torque, LQR) in a loop without a learner.

    `initial_state(inputs0)` builds the controller state (part of the ODE state) from what
    the controller sees at the start; `control` returns the plant-frame term and the state
    derivative.
    """

    @abc.abstractmethod
    def initial_state(self, inputs0: ControllerInputs) -> PyTree:
        """Initial controller state."""

    @abc.abstractmethod
    def control(
        self, t: ScalarLike, inputs: ControllerInputs, state: PyTree
    ) -> tuple[Array, PyTree]:
        """`(term, d state/dt)`."""


class AbstractFeedbackController(AbstractRobustController):
    """A controller that acts on the error system's feedback error alone.

    `init(e0)` builds the controller state from the initial feedback error; `__call__`
    returns the plant-frame term and the state derivative. Each vector-valued parameter has
    one entry per feedback channel.
    """

    @abc.abstractmethod
    def init(self, feedback0: Array) -> PyTree:
        """Initial controller state."""

    @abc.abstractmethod
    def __call__(self, t: ScalarLike, feedback: Array, state: PyTree) -> tuple[Array, PyTree]:
        """`(term, d state/dt)`."""

    def initial_state(self, inputs0):
        return self.init(inputs0.feedback)

    def control(self, t, inputs, state):
        return self(t, inputs.feedback, state)


class NoRobustControl(AbstractFeedbackController):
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
