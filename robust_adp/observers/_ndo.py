import abc

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .. import _checks
from .._linalg import left_inverse
from ._base import AbstractObserver


class AbstractObserverGain(eqx.Module):
    """The design function `P(X)` of a nonlinear disturbance observer; `dP/dX` by autodiff."""

    @abc.abstractmethod
    def __call__(self, state: Array) -> Array:
        """`P(X)`, shape `(l,)`."""

    def jacobian(self, state: Array) -> Array:
        """`dP/dX`, shape `(l, n)`."""
        return jax.jacfwd(self.__call__)(state)


class LinearObserverGain(AbstractObserverGain):
    """`P(X) = scale * L X[start:start + k]`.

    The thesis's (4.31) is `scale = 390`, `L = [[100, 0, 0], [0, 57, 2.16], [0, 1.44, 5.4]]` on
    `e_nu = X[0:3]`; `L = diag(5, 3, 2) M`, so `H = dP/dX G_d = 390 diag(5, 3, 2)`.

    **Arguments:**

    - `scale`: the positive factor in front of `L` (390 in the thesis).
    - `matrix`: `L`, `(l, k)`: one row per disturbance channel, one column per state entry.
    - `start`: the first entry of `X` that `L` multiplies (0: `e_nu` of the vessel).
    """

    scale: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    matrix: Float[Array, "l k"] = eqx.field(converter=jnp.asarray)
    start: int = eqx.field(static=True, default=0)

    def __check_init__(self):
        _checks.shape("scale", self.scale, ())
        _checks.positive("scale", self.scale)
        _checks.shape("matrix", self.matrix, (None, None))
        _checks.finite("matrix", self.matrix)
        if not (isinstance(self.start, int) and self.start >= 0):
            raise ValueError(f"start: must be a non-negative integer, got {self.start!r}")

    def __call__(self, state):
        k = self.matrix.shape[1]
        return self.scale * (self.matrix @ state[self.start : self.start + k])

    def jacobian(self, state):
        """`dP/dX = scale [0 L 0]`, constant: written out rather than differentiated."""
        k = self.matrix.shape[1]
        block = self.scale * self.matrix
        zeros = jnp.zeros((block.shape[0], state.shape[0]), jnp.result_type(block, state))
        return zeros.at[:, self.start : self.start + k].set(block)


class NDOState(eqx.Module):
    """The observer's internal variable `y`."""

    y: Array


class NonlinearDisturbanceObserver(AbstractObserver):
    """Nonlinear disturbance observer for `X' = F(X) + G_u(X) u + G_d(X) Delta`.

    `Delta_hat = y + P(X)`, `y' = -dP/dX (G_u u + G_d y + G_d P(X) + F(X))`; with
    `H = dP/dX G_d` positive definite the error `Delta - Delta_hat` decays at least like
    `exp(-lambda_min(H) t)` for constant `Delta` (Theorem 2.2). `u` is every input the plant
    receives besides the feed-forward (`ClosedLoop`), so `Delta` is the error system's
    uncertainty: the disturbance for the vessel, `f + d` (3.6) for a sliding variable. The
    compensation is `d(X) Delta_hat` with `d = -G_u^+ G_d` (Theorem 4.1; `-I` when
    `G_u = G_d`), `G_u^+` the left pseudo-inverse of a full-column-rank `G_u`.

    The thesis prints `d/dt Delta_hat = y + P` and a transpose on `dP/dX`; both are typos (the
    proof (2.38)-(2.39) needs `Delta_hat = y + P` and `dP/dX` as an `l x n` Jacobian).

    **Arguments:**

    - `gain`: `P(X)`.
    - `initial_estimate`: `Delta_hat(0)` (0 assumed; the thesis does not state it), so
      `y(0) = Delta_hat(0) - P(X(0))`.

    Thesis: eq. (2.35)-(2.40), (4.17), (4.23)-(4.24), (4.31).
    """

    gain: AbstractObserverGain
    initial_estimate: Float[Array, " l"] = eqx.field(converter=jnp.asarray)

    def init(self, signals):
        return NDOState(y=self.initial_estimate - self.gain(signals.state))

    def estimate(self, signals, state):
        return state.y + self.gain(signals.state)

    def compensation(self, signals, estimate):
        g_u, g_d = signals.input_matrix, signals.disturbance_matrix
        return -left_inverse(g_u) @ (g_d @ estimate)

    def vector_field(self, signals, control, state):
        p = self.gain(signals.state)
        dp = self.gain.jacobian(signals.state)
        g_d = signals.disturbance_matrix
        x_dot = signals.drift + signals.input_matrix @ control + g_d @ (state.y + p)
        return NDOState(y=-dp @ x_dot)

    def gain_matrix(self, signals) -> Array:
        """`H(X) = dP/dX G_d` (Theorem 2.2)."""
        return self.gain.jacobian(signals.state) @ signals.disturbance_matrix
