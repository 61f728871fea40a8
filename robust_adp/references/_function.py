from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp

from .._custom_types import Array
from .._user_functions import (
    SCALAR_TIME,
    ReadParameters,
    as_arrays,
    checked_once,
    output_shape,
    parameter_shapes,
)
from ._base import AbstractReference, ReferenceSignals


class FunctionReference(AbstractReference):
    """A reference given as a smooth function of time, `q_ref = r(t, parameters)`, with its
    velocity and acceleration by forward-mode autodiff.

    Its generator state is the clock, `z = [t]`, `z' = 1`: that keeps the closed loop
    autonomous, as the learner's augmented state `X = [errors, z]` needs, at the price of a
    component of `X` that grows without bound (a basis should not use it). For a periodic
    reference an exosystem (`LinearExosystem`) keeps `X` bounded.

    **Arguments:**

    - `function`: `r(t, parameters) -> (n,)`, twice differentiable.
    - `parameters`: a dict of named arrays passed to it (sweepable as
      `reference.parameters.<name>`).
    - `t0`: the start time of the run (`z(0) = [t0]`).
    """

    function: Callable = eqx.field(static=True)
    parameters: dict[str, Array] = eqx.field(converter=as_arrays, default_factory=dict)
    t0: float = eqx.field(static=True, default=0.0)

    def __check_init__(self):
        if not callable(self.function):
            raise ValueError(f"function: must be a function, got {self.function!r}")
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
            raise ValueError(f"function: must return a vector (n,), got shape {shape}")
        read.refuse_unread("function")

    def _position(self, t):
        return self.function(t, self.parameters)

    def init(self):
        return jnp.array([self.t0], dtype=float)

    def vector_field(self, state):
        return jnp.ones_like(state)

    def signals(self, state):
        t = state[0]

        def velocity(t):
            return jax.jvp(self._position, (t,), (jnp.ones_like(t),))

        (position, speed), (_, acceleration) = jax.jvp(velocity, (t,), (jnp.ones_like(t),))
        return ReferenceSignals(position=position, velocity=speed, acceleration=acceleration)
