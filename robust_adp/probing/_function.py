from collections.abc import Callable

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .. import _checks
from .._user_functions import (
    SCALAR_TIME,
    ReadParameters,
    as_arrays,
    checked_once,
    output_shape,
    parameter_shapes,
)
from ._base import AbstractProbingSignal


class FunctionProbing(AbstractProbingSignal):
    """A user's probing signal `n(t) = function(t, parameters)` for `t < t_off`, zero after.

    The switch-off `t_off` is a declared jump time, so adaptive solves step exactly to it.

    **Arguments:**

    - `function`: `n(t, parameters) -> (m,)`, a plain JAX function (a config names it as
      `"module:function"`).
    - `t_off`: the switch-off time.
    - `parameters`: a dict of named arrays passed to it (sweepable as
      `probing.parameters.<name>`).
    """

    function: Callable = eqx.field(static=True)
    # A float whatever is given: diffrax refuses integer jump times.
    t_off: Float[Array, ""] = eqx.field(converter=lambda t: jnp.asarray(t, float))
    parameters: dict[str, Array] = eqx.field(converter=as_arrays, default_factory=dict)

    def __check_init__(self):
        if not callable(self.function):
            raise ValueError(f"function: must be a function, got {self.function!r}")
        _checks.shape("t_off", self.t_off, ())
        _checks.non_negative("t_off", self.t_off)
        shapes = parameter_shapes(self.parameters)
        checked_once(self._check_function, type(self), self.function, shapes)

    def _check_function(self) -> None:
        """The function's output shape on a scalar `t` (abstractly), and every parameter read
        by it."""
        read = ReadParameters(self.parameters)
        shape = output_shape(
            "function", lambda t: self.function(t, read), SCALAR_TIME, "a scalar t"
        )
        if len(shape) != 1:
            raise ValueError(f"function: must return a vector (m,), got shape {shape}")
        read.refuse_unread("function")

    def _signal(self, t):
        return self.function(t, self.parameters)

    def __call__(self, t):
        return jnp.where(t < self.t_off, self._signal(t), 0.0)

    def jump_times(self):
        return jnp.reshape(self.t_off, (1,))
