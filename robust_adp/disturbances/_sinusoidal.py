import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._base import AbstractDisturbance


class SinusoidalDisturbance(AbstractDisturbance):
    """`d_i(t) = amplitude_i sin(frequency_i t + phase_i)`.

    The arm's `d = [50 sin t, 50 cos t]` is amplitude 50, frequency 1, phase `[0, pi/2]`.

    Thesis: Section 3.3.1 (the disturbance of the arm study).
    """

    amplitude: Float[Array, " n"] = eqx.field(converter=jnp.asarray)
    frequency: Float[Array, " n"] = eqx.field(converter=jnp.asarray)
    phase: Float[Array, " n"] = eqx.field(converter=jnp.asarray)

    def __call__(self, t, plant_state):
        return self.amplitude * jnp.sin(self.frequency * t + self.phase)


class ZeroDisturbance(AbstractDisturbance):
    """No disturbance."""

    dim: int = eqx.field(static=True)

    def __call__(self, t, plant_state):
        return jnp.zeros(self.dim)
