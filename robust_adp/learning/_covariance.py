import abc
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .. import _checks
from .._linalg import definiteness_margin


class AbstractCovariancePolicy(eqx.Module):
    """What happens to the critic covariance `lam` outside its continuous update.

    A policy with `has_events` declares a continuous event condition (an event fires where it
    crosses zero downwards) and the jump applied there; the simulation layer locates the event
    by root finding and restarts the solve, so the jump is exact.

    Thesis: eq. (3.25) (`phi1 I <= lam <= phi0 I`).
    """

    has_events: eqx.AbstractClassVar[bool]

    @abc.abstractmethod
    def condition(self, covariance: Array) -> Array:
        """Event function; the event fires when it crosses zero from above."""

    @abc.abstractmethod
    def reset(self, covariance: Array) -> Array:
        """Covariance after the event."""


class NoCovarianceReset(AbstractCovariancePolicy):
    """The covariance evolves by (3.24) alone."""

    has_events: ClassVar[bool] = False

    def condition(self, covariance):
        return jnp.ones(())

    def reset(self, covariance):
        return covariance


class CovarianceReset(AbstractCovariancePolicy):
    """Covariance resetting: `lam -> phi0 I` when `lambda_min(lam)` falls to `phi1`.

    **Arguments:**

    - `phi0`: the reset level (20 in the vessel study).
    - `phi1`: the floor that triggers the reset (12 in the vessel study).

    Thesis: eq. (3.25), (4.29).
    """

    has_events: ClassVar[bool] = True
    phi0: Float[Array, ""] = eqx.field(converter=jnp.asarray)
    phi1: Float[Array, ""] = eqx.field(converter=jnp.asarray)

    def __check_init__(self):
        for name in ("phi0", "phi1"):
            _checks.shape(name, getattr(self, name), ())
            _checks.positive(name, getattr(self, name))
        phi0, phi1 = _checks.concrete(self.phi0), _checks.concrete(self.phi1)
        if phi0 is not None and phi1 is not None and not phi1 < phi0:
            raise ValueError(
                f"phi1: must be smaller than phi0 = {float(phi0):g}, got {float(phi1):g}"
            )

    def condition(self, covariance):
        """`definiteness_margin(lam - phi1 I)`: it crosses zero where `lambda_min(lam)` crosses
        `phi1`, with its slope, without an eigenvalue solver at every step."""
        eye = jnp.eye(covariance.shape[0], dtype=covariance.dtype)
        return definiteness_margin(covariance - self.phi1 * eye)

    def reset(self, covariance):
        return self.phi0 * jnp.eye(covariance.shape[0], dtype=covariance.dtype)
