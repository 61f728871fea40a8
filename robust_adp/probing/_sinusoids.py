import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from .. import _checks
from ._base import AbstractProbingSignal


def _real(value) -> Array:
    return jnp.asarray(value, dtype=jnp.result_type(float))


def _powers(value) -> Array:
    """Integers where the values are whole numbers (a TOML array arrives as floats). Integer
    exponents keep `sin(.)^0 = 1` with a zero derivative where the sine vanishes; a float
    exponent 0 has the derivative `0 * sin^-1 = nan` there."""
    array = jnp.asarray(value)
    values = _checks.concrete(array)
    if values is not None and np.all(np.isfinite(values)) and np.all(values == np.round(values)):
        return jnp.asarray(values.astype(np.int64))
    return array


class SumOfSinusoidsProbing(AbstractProbingSignal):
    """`n_i(t) = sum_k a_ik prod_j sin(w_ikj t + phi_ikj)^p_ikj` for `t < t_off`, zero afterwards.

    Each of the `m` channels is a sum of `k` terms; each term is an amplitude times a product
    of `f` factors `sin(w t + phi)^p`. A cosine is a factor with phase `pi/2`; a factor with
    power 0 is 1, which pads terms that have fewer factors than the longest. With
    `(m, k)` frequencies (one factor per term) and no phases this is the plain sum
    `n_i = sum_k a_ik sin(w_ik t)`. For example `n(t) = 2 sin(3t)^2 cos(5t) + sin(t + 0.4)` is
    `amplitude = [[2, 1]]`, `frequency = [[[3, 5], [1, 0]]]`,
    `phase = [[[0, pi/2], [0.4, 0]]]`, `power = [[[2, 1], [1, 0]]]`.

    The switch-off `t_off` is a declared jump time, so adaptive solves step exactly to it.

    **Arguments:**

    - `amplitude`: `a`, shape `(m, k)`.
    - `frequency`: `w` in rad/s, shape `(m, k, f)`, or `(m, k)` for one factor per term.
    - `t_off`: the switch-off time.
    - `phase`: `phi` in rad, shaped like `frequency` (default zeros; `(m, k)` with `(m, k)`
      frequencies).
    - `power`: `p`, non-negative whole numbers shaped like `frequency` (default ones).

    The thesis's arm signal (3.43) is an instance: `ThesisArmProbing` writes it out.
    """

    amplitude: Float[Array, "m k"] = eqx.field(converter=_real)
    frequency: Float[Array, "m k f"] = eqx.field(converter=_real)
    t_off: Float[Array, ""] = eqx.field(converter=_real)
    phase: Float[Array, "m k f"] = eqx.field(converter=_real)
    power: Int[Array, "m k f"] = eqx.field(converter=_powers)

    def __init__(self, amplitude, frequency, t_off, phase=None, power=None):
        frequency = jnp.asarray(frequency)
        phase = jnp.zeros(frequency.shape) if phase is None else jnp.asarray(phase)
        power = jnp.ones(frequency.shape, dtype=int) if power is None else jnp.asarray(power)
        if frequency.ndim == 2:
            # One factor per term: (m, k) phases and powers get the factor axis with the
            # frequencies.
            frequency, phase, power = (
                a[..., None] if a.ndim == 2 else a for a in (frequency, phase, power)
            )
        self.amplitude = amplitude
        self.frequency = frequency
        self.t_off = t_off
        self.phase = phase
        self.power = power

    def __check_init__(self):
        _checks.shape("amplitude", self.amplitude, (None, None), " (channels, terms)")
        _checks.finite("amplitude", self.amplitude)
        terms = jnp.shape(self.amplitude)
        _checks.shape("frequency", self.frequency, (*terms, None), " like amplitude, plus factors")
        _checks.finite("frequency", self.frequency)
        factors = jnp.shape(self.frequency)
        _checks.shape("phase", self.phase, factors, " like frequency")
        _checks.finite("phase", self.phase)
        _checks.shape("power", self.power, factors, " like frequency")
        _checks.non_negative("power", self.power)
        power = _checks.concrete(self.power)
        if power is not None and not np.issubdtype(power.dtype, np.integer):
            raise ValueError(f"power: must be whole numbers, got {power.tolist()}")
        _checks.shape("t_off", self.t_off, ())
        _checks.non_negative("t_off", self.t_off)

    def __call__(self, t):
        # Integer exponents (see `_powers`); a traced power is cast the same way.
        factors = jnp.sin(self.frequency * t + self.phase) ** self.power.astype(int)
        signal = jnp.sum(self.amplitude * jnp.prod(factors, axis=-1), axis=-1)
        return jnp.where(t < self.t_off, signal, 0.0)

    def jump_times(self):
        return jnp.reshape(self.t_off, (1,))
