import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .. import _checks
from ._base import AbstractFeedbackController, sign


class TimeVaryingRISEState(eqx.Module):
    """`rho`, the running integral of `s` (the argument of `alpha(.)`), and `s(0)`."""

    rho: Array
    feedback_integral: Array
    feedback0: Array


def saturated_power_gain(x: Array, k0: Array, gamma: Array, delta: Array) -> Array:
    """`k0 |x|^(gamma - 1)` if `|x| > delta`, else `k0 delta^(gamma - 1)`.

    Thesis: eq. (2.30) (`Ks`, with `ks0, gamma1, delta1`) and (2.31) (`alpha`, with
    `alpha0, gamma2, delta2`).
    """
    magnitude = jnp.maximum(jnp.abs(x), delta)
    return k0 * magnitude ** (gamma - 1)


class TimeVaryingRISE(AbstractFeedbackController):
    """RISE with nonlinear gains, elementwise on the filtered error `s`.

    `eps = (Ks(s) + 1) s - c (Ks(s(0)) + 1) s(0) + rho`,
    `rho' = (ks0 + 1) alpha(a) s + beta sgn(s)`, with `Ks`, `alpha` from (2.30)-(2.31).

    The argument `a` of `alpha` is ambiguous in the thesis: (2.31) writes the error itself,
    the prose after it says the integral of the filtered error. `alpha_argument = "integral"`
    uses `a = integral of s` (default: it matches the thesis's energy within 1 %; README,
    "Reproducing Chapter 3"), `"error"` uses `a = s` as printed.

    **Arguments:**

    - `ks0`, `gamma1`, `delta1`: proportional gain function (2.30); `(200, 200)`, 0.96, 0.05.
    - `alpha0`, `gamma2`, `delta2`: integral gain function (2.31); `(5, 80)`, 1.6, 2.81.
    - `beta`: sign gain (5).
    - `alpha_argument`: `"integral"` or `"error"`, see above.
    - `subtract_initial`: `c = 1` (true) or `c = 0` (false) above.
    - `sign_width`: 0 for the exact `sgn`, positive for `tanh(s / width)`.

    Thesis: eq. (2.29)-(2.31), (3.27)-(3.28).
    """

    ks0: Float[Array, " n"] = eqx.field(converter=jnp.asarray)
    gamma1: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    delta1: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    alpha0: Float[Array, " n"] = eqx.field(converter=jnp.asarray)
    gamma2: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    delta2: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    beta: Float[Array, " n"] = eqx.field(converter=jnp.asarray)
    alpha_argument: str = eqx.field(static=True, default="integral")
    subtract_initial: bool = eqx.field(static=True, default=True)
    sign_width: Float[Array, ""] = eqx.field(converter=jnp.asarray, default=0.0)

    def __check_init__(self):
        for name in ("ks0", "gamma1", "delta1", "alpha0", "gamma2", "delta2", "beta"):
            _checks.positive(name, getattr(self, name))
        _checks.one_of("alpha_argument", self.alpha_argument, ("integral", "error"))
        _checks.boolean("subtract_initial", self.subtract_initial)
        _checks.shape("sign_width", self.sign_width, ())
        _checks.non_negative("sign_width", self.sign_width)

    def proportional_gain(self, s: Array) -> Array:
        """`Ks(s)`, (2.30)."""
        return saturated_power_gain(s, self.ks0, self.gamma1, self.delta1)

    def integral_gain(self, argument: Array) -> Array:
        """`alpha(.)`, (2.31)."""
        return saturated_power_gain(argument, self.alpha0, self.gamma2, self.delta2)

    def init(self, feedback0):
        zeros = jnp.zeros_like(feedback0)
        return TimeVaryingRISEState(rho=zeros, feedback_integral=zeros, feedback0=feedback0)

    def __call__(self, t, feedback, state):
        s, s0 = feedback, state.feedback0
        initial = (self.proportional_gain(s0) + 1) * s0 if self.subtract_initial else 0.0 * s0
        estimate = (self.proportional_gain(s) + 1) * s - initial + state.rho
        argument = state.feedback_integral if self.alpha_argument == "integral" else s
        drho = (self.ks0 + 1) * self.integral_gain(argument) * s + self.beta * sign(
            s, self.sign_width
        )
        derivative = TimeVaryingRISEState(
            rho=drho, feedback_integral=s, feedback0=jnp.zeros_like(s)
        )
        return estimate, derivative
