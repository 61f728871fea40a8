import abc

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .. import _checks
from .._custom_types import PyTree
from .._linalg import inv_small
from ..error_systems import ErrorSignals
from ._basis import AbstractBasis
from ._covariance import AbstractCovariancePolicy, NoCovarianceReset


class LearnerOutput(eqx.Module):
    """Control, learning-state derivative and the Bellman error `delta` (for diagnostics)."""

    control: Array
    state_derivative: PyTree
    bellman_error: Array


class AbstractLearner(eqx.Module):
    """An online learner producing the optimal-control part `u` of the input.

    A learner with `has_events` declares an event condition and the jump applied there (see
    `AbstractCovariancePolicy`).
    """

    @property
    @abc.abstractmethod
    def has_events(self) -> bool:
        """Whether `event_condition`/`apply_event` are in use."""

    @abc.abstractmethod
    def init(self) -> PyTree:
        """Initial learning state."""

    @abc.abstractmethod
    def __call__(self, signals: ErrorSignals, state: PyTree) -> LearnerOutput:
        """Control and learning dynamics at the current error signals."""

    @abc.abstractmethod
    def event_condition(self, state: PyTree) -> Array:
        """Event function of the learning state (fires on a downward zero crossing)."""

    @abc.abstractmethod
    def apply_event(self, state: PyTree) -> PyTree:
        """Learning state after an event."""


class NoLearner(AbstractLearner):
    """`u = 0`: the baseline controllers alone."""

    @property
    def has_events(self) -> bool:
        return False

    def event_condition(self, state):
        return jnp.ones(())

    def apply_event(self, state):
        return state

    def init(self):
        return None

    def __call__(self, signals, state):
        m = signals.input_matrix.shape[1]
        return LearnerOutput(
            control=jnp.zeros(m), state_derivative=None, bellman_error=jnp.zeros(())
        )


class ActorCriticState(eqx.Module):
    """Critic weights `Wc`, actor weights `Wa` and the critic's covariance `lam`."""

    critic_weights: Array
    actor_weights: Array
    covariance: Array


class ActorCritic(AbstractLearner):
    """Synchronous actor-critic with a least-squares critic and a gradient actor.

    For `X' = A(X) + B(X) u` and cost `c (X' Q_T X + u' R u)` (`c = 1/2` in Chapter 3, 1 in
    Chapter 4), where `Q_T` is `Q` on the named blocks `Q_on` of `X` and zero elsewhere:

    - actor: `u = -k R^-1 B' dpsi' Wa`; `k = 1` is optimal for `c = 1/2`, `k = 1/2` for `c = 1`;
    - Bellman error: `sigma = dpsi (A + B u)`, `delta = Wc' sigma + c (X' Q_T X + u' R u)`;
    - critic: `Wc' = -kc lam sigma delta / (1 + v sigma' lam sigma)`,
      `lam' = -kc lam sigma sigma' lam / (1 + v sigma' lam sigma)`;
    - actor update: `Wa' = -ka1 / sqrt(1 + sigma' sigma) dpsi B R^-1 B' dpsi' (Wa - Wc) delta
      - ka2 (Wa - Wc)`.

    Chapter 3 prints `k = 1/2` with `c = 1/2`; that factor belongs to a cost without the 1/2
    weights (the HJB residual of the known solution is then `1/2 |s|^2`), so arm configs default
    to `k = 1`. The printed `lam sigma' ... lam` in (3.24) is a typo for `lam sigma sigma' lam`.

    **Arguments:**

    - `basis`: `psi`.
    - `Q`: the state weight on the blocks `Q_on` (`k x k`, symmetric positive definite).
    - `Q_on`: names of the error system's blocks of `X` that `Q` weights, in order (the arm's
      `("e1", "s")` gives `Q_T = blkdiag(Q, 0)` (3.15)); None weights the whole `X`.
    - `R`: the control weight (`m x m`, symmetric positive definite).
    - `kc`, `normaliser` (`v`), `ka1`, `ka2`: learning gains.
    - `actor_factor`: `k`; `cost_weight`: `c`.
    - `critic_weights0`, `actor_weights0`, `covariance0`: initial `Wc`, `Wa`, `lam` (`lam` as
      an `N x N` matrix or its `N` diagonal entries).
    - `covariance_policy`: `NoCovarianceReset()` or `CovarianceReset(phi0, phi1)`.

    Thesis: eq. (3.14), (3.20)-(3.26); (4.18)-(4.22).
    """

    basis: AbstractBasis
    Q: Float[Array, "k k"] = eqx.field(converter=jnp.asarray)
    R: Float[Array, "m m"] = eqx.field(converter=jnp.asarray)
    kc: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    normaliser: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    ka1: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    ka2: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    actor_factor: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    cost_weight: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    critic_weights0: Float[Array, " N"] = eqx.field(converter=jnp.asarray)
    actor_weights0: Float[Array, " N"] = eqx.field(converter=jnp.asarray)
    covariance0: Float[Array, "N N"] | Float[Array, " N"] = eqx.field(converter=jnp.asarray)
    covariance_policy: AbstractCovariancePolicy = NoCovarianceReset()
    Q_on: tuple[str, ...] | None = eqx.field(
        static=True, default=None, converter=lambda names: None if names is None else tuple(names)
    )

    def __check_init__(self):
        _checks.symmetric_positive_definite("Q", self.Q)
        _checks.symmetric_positive_definite("R", self.R)
        for name in ("kc", "normaliser", "actor_factor", "cost_weight"):
            _checks.shape(name, getattr(self, name), ())
            _checks.positive(name, getattr(self, name))
        for name in ("ka1", "ka2"):
            _checks.shape(name, getattr(self, name), ())
            _checks.non_negative(name, getattr(self, name))
        size = self.basis.size
        for name in ("critic_weights0", "actor_weights0"):
            _checks.shape(name, getattr(self, name), (size,), f" (the basis has {size} terms)")
            _checks.finite(name, getattr(self, name))
        if jnp.ndim(self.covariance0) == 1:
            _checks.shape(
                "covariance0", self.covariance0, (size,), f" (the basis has {size} terms)"
            )
            _checks.positive("covariance0", self.covariance0)
        else:
            _checks.shape(
                "covariance0", self.covariance0, (size, size), f" (the basis has {size} terms)"
            )
            _checks.symmetric_positive_definite("covariance0", self.covariance0)
        if self.Q_on is not None and not all(isinstance(name, str) for name in self.Q_on):
            raise ValueError(f"Q_on: must be a list of block names, got {list(self.Q_on)}")
        if self.Q_on is not None and not self.Q_on:
            raise ValueError("Q_on: must name at least one block of X (leave it out for all of X)")

    def weighted_state(self, signals: ErrorSignals) -> Array:
        """The blocks `Q_on` of `X`, concatenated (the part of `X` that `Q` weights)."""
        if self.Q_on is None:
            return signals.state
        blocks = {name: (start, stop) for name, start, stop in signals.state_blocks}
        unknown = [name for name in self.Q_on if name not in blocks]
        if unknown:
            raise ValueError(
                f"Q_on: X has no block {unknown[0]!r} (its blocks: {', '.join(blocks) or 'none'})"
            )
        return jnp.concatenate([signals.state[slice(*blocks[name])] for name in self.Q_on])

    @property
    def has_events(self) -> bool:
        return self.covariance_policy.has_events

    def init(self):
        return ActorCriticState(
            critic_weights=self.critic_weights0,
            actor_weights=self.actor_weights0,
            covariance=jnp.diag(self.covariance0)
            if jnp.ndim(self.covariance0) == 1
            else self.covariance0,
        )

    def bellman_error(
        self, signals: ErrorSignals, critic_weights: Array, actor_weights: Array
    ) -> tuple[Array, Array, Array, Array]:
        """`(delta, sigma, u, dpsi)`: the Bellman error (3.22) under the actor's policy (3.21)."""
        x, b = signals.state, signals.input_matrix
        if self.R.shape != (b.shape[1],) * 2:
            raise ValueError(
                f"R: must be {b.shape[1]}x{b.shape[1]} (the inputs), got {self.R.shape}"
            )
        dpsi = self.basis.jacobian(x)
        control = -self.actor_factor * inv_small(self.R) @ (b.T @ (dpsi.T @ actor_weights))
        sigma = dpsi @ (signals.drift + b @ control)
        weighted = self.weighted_state(signals)
        if self.Q.shape != (weighted.shape[0],) * 2:
            raise ValueError(
                f"Q: must be {weighted.shape[0]}x{weighted.shape[0]} for Q_on = "
                f"{list(self.Q_on) if self.Q_on is not None else 'all of X'}, got {self.Q.shape}"
            )
        cost = weighted @ self.Q @ weighted + control @ self.R @ control
        delta = critic_weights @ sigma + self.cost_weight * cost
        return delta, sigma, control, dpsi

    def __call__(self, signals, state):
        wc, wa, lam = state.critic_weights, state.actor_weights, state.covariance
        delta, sigma, control, dpsi = self.bellman_error(signals, wc, wa)
        lam_sigma = lam @ sigma
        gain = self.kc / (1 + self.normaliser * (sigma @ lam_sigma))
        d_critic = -gain * lam_sigma * delta
        d_covariance = -gain * jnp.outer(lam_sigma, lam_sigma)
        dpsi_b = dpsi @ signals.input_matrix
        weight_gap = wa - wc
        actor_metric = dpsi_b @ (inv_small(self.R) @ (dpsi_b.T @ weight_gap))
        d_actor = (
            -self.ka1 / jnp.sqrt(1 + sigma @ sigma) * actor_metric * delta - self.ka2 * weight_gap
        )
        derivative = ActorCriticState(
            critic_weights=d_critic, actor_weights=d_actor, covariance=d_covariance
        )
        return LearnerOutput(control=control, state_derivative=derivative, bellman_error=delta)

    def event_condition(self, state):
        return self.covariance_policy.condition(state.covariance)

    def apply_event(self, state):
        return ActorCriticState(
            critic_weights=state.critic_weights,
            actor_weights=state.actor_weights,
            covariance=self.covariance_policy.reset(state.covariance),
        )
