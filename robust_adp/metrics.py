"""Performance metrics: pure functions of a trajectory's samples.

Thesis: eq. (3.44) RMSE, (3.45) energy, (3.46) weight convergence error.
"""

import jax.numpy as jnp

from ._custom_types import Array


def rmse(tracking_error: Array) -> Array:
    """`sqrt(1/N sum_i |e(i)|^2)` over the samples (rows) of `tracking_error`.

    Thesis: eq. (3.44) (the error summed over the joints, averaged over samples).
    """
    return jnp.sqrt(jnp.mean(jnp.sum(tracking_error**2, axis=-1), axis=-1))


def energy(plant_input: Array) -> Array:
    """`E_T = sum_i sum_j |tau_i(j)|` over the samples `j` and the channels `i`.

    Thesis: eq. (3.45).
    """
    return jnp.sum(jnp.abs(plant_input), axis=(-2, -1))


def weight_error(weights: Array, ideal: Array) -> Array:
    """`CE = ||W_hat - W||_2`.

    Thesis: eq. (3.46) (printed `|W_hat - W|`; the Euclidean norm reproduces Table 3.1's
    0.0771 and 0.0450 from its own weights).
    """
    return jnp.linalg.norm(weights - ideal, axis=-1)


__all__ = ["energy", "rmse", "weight_error"]
