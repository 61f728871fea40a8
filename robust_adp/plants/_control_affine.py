from collections.abc import Callable
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import _checks
from .._custom_types import Array
from .._user_functions import output_shape
from ._base import AbstractPlant


class ControlAffineSystem(AbstractPlant):
    """A user's control-affine system `x' = f(x) + g(x) (u + d)`.

    `drift` and `input_matrix` are plain JAX functions of the state (static fields: loops
    holding them stack under `jax.vmap`); the disturbance enters through the input channel.
    Both are evaluated abstractly on an `x` of shape `(n,)` when the system is built (a
    wrong shape or a failing call is one line naming the function), and on the initial
    state when a loop is built (`check_state`: `f(x0)` and `g(x0)` finite).

    **Arguments:**

    - `drift`: `f(x) -> (n,)`.
    - `input_matrix`: `g(x) -> (n, m)`, `m >= 1`.
    - `state_dim`: `n`, used to check the functions and initial states.

    Thesis: eq. (2.18).
    """

    drift: Callable[[Array], Array] = eqx.field(static=True)
    input_matrix: Callable[[Array], Array] = eqx.field(static=True)
    state_dim: int = eqx.field(static=True)

    state_type: ClassVar[type | None] = None

    def __check_init__(self):
        n = self.state_dim
        if isinstance(n, bool) or not (isinstance(n, int) and n > 0):
            raise ValueError(f"state_dim: must be a positive integer, got {n!r}")
        for name in ("drift", "input_matrix"):
            if not callable(getattr(self, name)):
                raise ValueError(f"{name}: must be a function, got {getattr(self, name)!r}")
        x = jax.ShapeDtypeStruct((n,), jnp.float64)
        what = f"x of shape ({n},)"
        shape = output_shape("drift", self.drift, x, what)
        if shape != (n,):
            raise ValueError(f"drift: must return shape ({n},), got {shape}")
        shape = output_shape("input_matrix", self.input_matrix, x, what)
        if len(shape) != 2 or shape[0] != n or shape[1] < 1:
            raise ValueError(f"input_matrix: must return shape ({n}, m) with m >= 1, got {shape}")

    def vector_field(self, state: Array, control_input: Array, disturbance: Array) -> Array:
        return self.drift(state) + self.input_matrix(state) @ (control_input + disturbance)

    def check_state(self, state) -> None:
        """The state's shape, and `f(x0)`, `g(x0)` finite (where `x0` is concrete)."""
        shape = jnp.shape(state)
        if shape != (self.state_dim,):
            raise ValueError(f"initial: must have shape ({self.state_dim},), got {shape}")
        x0 = _checks.concrete(state)
        if x0 is None:
            return
        for name, value in zip(("drift", "input_matrix"), _functions_at(self, x0), strict=True):
            value = _checks.concrete(value)
            if value is not None and not np.all(np.isfinite(value)):
                symbol = "f" if name == "drift" else "g"
                raise ValueError(
                    f"{name}: {symbol}(x0) is not finite at x0 = {_checks.show(x0)}, got "
                    f"{_checks.show(value)}"
                )


_functions_at = eqx.filter_jit(lambda system, x: (system.drift(x), system.input_matrix(x)))
