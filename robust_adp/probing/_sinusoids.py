import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .. import _checks
from ._base import AbstractProbingSignal


class SumOfSinusoidsProbing(AbstractProbingSignal):
    """`n_i(t) = sum_k amplitude_ik sin(frequency_ik t)` for `t < t_off`, zero afterwards.

    A generic exploration signal for user systems (the thesis's (3.43) is a fixed instance
    of this family, see `ThesisArmProbing`).
    """

    amplitude: Float[Array, "m k"] = eqx.field(converter=jnp.asarray)
    frequency: Float[Array, "m k"] = eqx.field(converter=jnp.asarray)
    t_off: Float[Array, ""] = eqx.field(converter=jnp.asarray)

    def __check_init__(self):
        _checks.finite("amplitude", self.amplitude)
        _checks.shape("frequency", self.frequency, jnp.shape(self.amplitude), " like amplitude")
        _checks.finite("frequency", self.frequency)
        _checks.shape("t_off", self.t_off, ())
        _checks.non_negative("t_off", self.t_off)

    def __call__(self, t):
        signal = jnp.sum(self.amplitude * jnp.sin(self.frequency * t), axis=-1)
        return jnp.where(t < self.t_off, signal, 0.0)

    def jump_times(self):
        return jnp.reshape(self.t_off, (1,))
