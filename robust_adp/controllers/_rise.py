import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .. import _checks
from ._base import AbstractFeedbackController, sign


class RISEState(eqx.Module):
    """`rho`, the integral part of RISE, and the initial error `s(0)` it subtracts."""

    rho: Array
    feedback0: Array


class RISE(AbstractFeedbackController):
    """Robust integral of the sign of the error, elementwise on the filtered error `s`.

    `eps = (ks + 1)(s - c s(0)) + rho`, `rho' = (ks + 1) alpha s + beta sgn(s)`, `rho(0) = 0`,
    with `c = 1` (the thesis's `-(ks + 1) s(0)` term, so `eps(0) = 0`) or `c = 0`.

    **Arguments:**

    - `ks`: proportional gain (per channel; the thesis's `diag(210, 210)`).
    - `alpha`: integral gain (`diag(9.3, 149)`).
    - `beta`: sign gain (5).
    - `subtract_initial`: `c = 1` (true) or `c = 0` (false) above.
    - `sign_width`: 0 for the exact `sgn`, positive for `tanh(s / width)`.

    Thesis: eq. (2.26), used in (3.29).
    """

    ks: Float[Array, " n"] = eqx.field(converter=jnp.asarray)
    alpha: Float[Array, " n"] = eqx.field(converter=jnp.asarray)
    beta: Float[Array, " n"] = eqx.field(converter=jnp.asarray)
    subtract_initial: bool = eqx.field(static=True, default=True)
    sign_width: Float[Array, ""] = eqx.field(converter=jnp.asarray, default=0.0)

    def __check_init__(self):
        for name in ("ks", "alpha", "beta"):
            _checks.positive(name, getattr(self, name))
        _checks.boolean("subtract_initial", self.subtract_initial)
        _checks.shape("sign_width", self.sign_width, ())
        _checks.non_negative("sign_width", self.sign_width)

    def init(self, feedback0):
        return RISEState(rho=jnp.zeros_like(feedback0), feedback0=feedback0)

    def __call__(self, t, feedback, state):
        s = feedback
        initial = state.feedback0 if self.subtract_initial else jnp.zeros_like(s)
        estimate = (self.ks + 1) * (s - initial) + state.rho
        drho = (self.ks + 1) * self.alpha * s + self.beta * sign(s, self.sign_width)
        return estimate, RISEState(rho=drho, feedback0=jnp.zeros_like(s))
