import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .. import _checks
from ._base import AbstractProbingSignal


class ThesisArmProbing(AbstractProbingSignal):
    """The arm study's sum-of-sinusoids exploration signal, switched off at `t_off`.

    `n1 = A (sin(-29t)^2 cos(28t) + sin(-19t)^2 cos(22t) + sin(20t) cos(16t))`,
    `n2 = A (sin(29t)^2 cos(27t) + sin(23t)^2 cos(19t) + sin(16t) cos(15t))`, `A = 75`,
    applied for `t < t_off` (25 s: "the first 25 seconds" of the 35 s run).

    **Arguments:**

    - `amplitude`: `A`, in the units of the plant input (N m).
    - `t_off`: the switch-off time, in s.

    Thesis: eq. (3.43).
    """

    amplitude: Float[Array, ""] = eqx.field(converter=jnp.asarray, default=75.0)
    t_off: Float[Array, ""] = eqx.field(converter=lambda t: jnp.asarray(t, float), default=25.0)

    def __check_init__(self):
        for name in ("amplitude", "t_off"):
            _checks.shape(name, getattr(self, name), ())
            _checks.non_negative(name, getattr(self, name))

    def __call__(self, t):
        n1 = (
            jnp.sin(-29 * t) ** 2 * jnp.cos(28 * t)
            + jnp.sin(-19 * t) ** 2 * jnp.cos(22 * t)
            + jnp.sin(20 * t) * jnp.cos(16 * t)
        )
        n2 = (
            jnp.sin(29 * t) ** 2 * jnp.cos(27 * t)
            + jnp.sin(23 * t) ** 2 * jnp.cos(19 * t)
            + jnp.sin(16 * t) * jnp.cos(15 * t)
        )
        return jnp.where(t < self.t_off, self.amplitude, 0.0) * jnp.stack([n1, n2])

    def jump_times(self):
        return jnp.reshape(self.t_off, (1,))
