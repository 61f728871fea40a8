from collections.abc import Callable
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp

from .._custom_types import Array
from .._observables import Dimension, Observable
from ._base import AbstractPlant


class ControlAffineSystem(AbstractPlant):
    """A user's control-affine system `x' = f(x) + g(x) (u + d)`.

    `drift` and `input_matrix` are plain JAX functions of the state (static fields: loops
    holding them stack under `jax.vmap`); the disturbance enters through the input channel.

    **Arguments:**

    - `drift`: `f(x) -> (n,)`.
    - `input_matrix`: `g(x) -> (n, m)`.
    - `state_dim`: `n`, used to check initial states.

    Thesis: eq. (2.18).
    """

    drift: Callable[[Array], Array] = eqx.field(static=True)
    input_matrix: Callable[[Array], Array] = eqx.field(static=True)
    state_dim: int = eqx.field(static=True)

    state_type: ClassVar[type | None] = None

    def observables(self):
        state = Dimension("state_component", "component of the state x", "x")
        inputs = Dimension("input_channel", "channel of the input u", "u")
        return {
            "state": Observable("state", None, "x", dimension=state),
            "input": Observable("input", None, "u", dimension=inputs),
            "disturbance": Observable("input disturbance", None, "d", dimension=inputs),
        }

    def vector_field(self, state: Array, control_input: Array, disturbance: Array) -> Array:
        return self.drift(state) + self.input_matrix(state) @ (control_input + disturbance)

    def check_state(self, state) -> None:
        shape = jnp.shape(state)
        if shape != (self.state_dim,):
            raise ValueError(f"initial: must have shape ({self.state_dim},), got {shape}")
