import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .. import _checks
from ._base import AbstractDisturbance


class SinusoidalDisturbance(AbstractDisturbance):
    """`d_i(t) = amplitude_i sin(frequency_i t + phase_i)`.

    The arm's `d = [50 sin t, 50 cos t]` is amplitude 50, frequency 1, phase `[0, pi/2]`.

    **Arguments:**

    - `amplitude`: per channel, in the units of the plant input (N m on the arm's joints).
    - `frequency`: per channel, in rad/s.
    - `phase`: per channel, in rad.

    Thesis: Section 3.3.1 (the disturbance of the arm study).
    """

    amplitude: Float[Array, " n"] = eqx.field(converter=jnp.asarray)
    frequency: Float[Array, " n"] = eqx.field(converter=jnp.asarray)
    phase: Float[Array, " n"] = eqx.field(converter=jnp.asarray)

    def __check_init__(self):
        _checks.shape("amplitude", self.amplitude, (None,))
        n = jnp.shape(self.amplitude)[0]
        for name in ("frequency", "phase"):
            _checks.shape(name, getattr(self, name), (n,), " like amplitude")
        for name in ("amplitude", "frequency", "phase"):
            _checks.finite(name, getattr(self, name))

    def __call__(self, t, plant_state):
        return self.amplitude * jnp.sin(self.frequency * t + self.phase)


class ZeroDisturbance(AbstractDisturbance):
    """No disturbance: zeros of length `dim`, or a scalar zero that broadcasts (`dim = None`).

    **Arguments:**

    - `dim`: the number of input channels (None: a scalar zero).
    """

    dim: int | None = eqx.field(static=True, default=None)

    def __call__(self, t, plant_state):
        return jnp.zeros(() if self.dim is None else self.dim)
