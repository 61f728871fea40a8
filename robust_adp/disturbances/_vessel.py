import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .. import _checks
from ..plants import rotation
from ._base import AbstractDisturbance


class VesselDisturbance(AbstractDisturbance):
    """Sinusoids plus a term proportional to the earth-frame velocity.

    `Delta_i = amplitude_i sin(frequency_i t + phase_i) + velocity_gain * (R(psi) nu)_i`; the
    thesis's (4.27) is amplitude `30 [4, 0.7, 0.25]`, frequency 1, phase `[1.2, 0.5, pi/2]`
    (the cosine), velocity gain `30 * 0.5 = 15`.

    **Arguments:**

    - `amplitude`: per axis (x, y, psi), in N, N and N m.
    - `frequency`: per axis, in rad/s.
    - `phase`: per axis, in rad.
    - `velocity_gain`: the gain on the earth-frame velocity `R(psi) nu` (N s/m on x, y).

    Thesis: eq. (4.27).
    """

    amplitude: Float[Array, "3"] = eqx.field(converter=jnp.asarray)
    frequency: Float[Array, "3"] = eqx.field(converter=jnp.asarray)
    phase: Float[Array, "3"] = eqx.field(converter=jnp.asarray)
    velocity_gain: Float[Array, ""] = eqx.field(converter=jnp.asarray)

    def __check_init__(self):
        for name in ("amplitude", "frequency", "phase"):
            _checks.shape(name, getattr(self, name), (3,))
            _checks.finite(name, getattr(self, name))
        _checks.shape("velocity_gain", self.velocity_gain, ())
        _checks.finite("velocity_gain", self.velocity_gain)

    def __call__(self, t, plant_state):
        earth_velocity = rotation(plant_state.eta[2]) @ plant_state.nu
        return self.amplitude * jnp.sin(self.frequency * t + self.phase) + (
            self.velocity_gain * earth_velocity
        )
