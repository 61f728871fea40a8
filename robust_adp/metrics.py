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


def rmse_of_integral(squared_error_integral: Array, duration) -> Array:
    """`sqrt(1/T int |e|^2 dt)`: the RMSE (3.44) in continuous time, from the integral of
    the squared error over a run of length `T` (per component, summed over its last axis).
    The sampled RMSE tends to it as the sampling step falls (they differ by the sampling's
    own error: its endpoint terms and the sum's quadrature error)."""
    return jnp.sqrt(jnp.sum(squared_error_integral, axis=-1) / duration)


def energy_of_integral(absolute_input_integral: Array, sample_dt) -> Array:
    """`1/dt int sum_i |tau_i| dt`: the energy (3.45) from the integral of the absolute
    input; the sampled sum over samples every `dt` (`sample_dt`) tends to it as `dt`
    falls."""
    return jnp.sum(absolute_input_integral, axis=-1) / sample_dt


def weight_error(weights: Array, ideal: Array) -> Array:
    """`CE = ||W_hat - W||_2`.

    Thesis: eq. (3.46) (printed `|W_hat - W|`; the Euclidean norm reproduces Table 3.1's
    0.0771 and 0.0450 from its own weights).
    """
    return jnp.linalg.norm(weights - ideal, axis=-1)


def settling_time(ts: Array, error: Array, fraction: float) -> Array:
    """First time after which `|error(t)| <= fraction |error(0)|` holds at every later sample.

    Used for the observer's convergence time (the thesis's "about 0.5 s", Section 4.4.2): with
    `Delta_hat(0) = 0`, `error(0) = Delta(0)`. Returns `inf` if the error never settles.
    """
    norm = jnp.linalg.norm(error, axis=-1)
    above = norm > fraction * norm[0]
    # Index of the last sample above the threshold; the settling time is the sample after it.
    last = jnp.max(jnp.where(above, jnp.arange(norm.shape[0]), -1))
    settled = last + 1 < norm.shape[0]
    return jnp.where(settled, ts[jnp.minimum(last + 1, norm.shape[0] - 1)], jnp.inf)


def rmse_against_length(tracking_error: Array) -> Array:
    """RMSE (3.44) of the first `k` samples, for every `k` (its dependence on the run length)."""
    squared = jnp.sum(tracking_error**2, axis=-1)
    return jnp.sqrt(jnp.cumsum(squared) / jnp.arange(1, squared.shape[0] + 1))


def trajectory_metrics(
    trajectory, *, components=None, ideal=None, settle_fraction: float = 0.05, sample_dt=None
) -> dict[str, Array]:
    """The scalar metrics of one `Trajectory` (traceable; `jax.vmap` it over a batch).

    `rmse` (3.44) over the error `components` (all if None), `energy` (3.45), and where the
    loop has them: `critic_weight_error`, `actor_weight_error` (3.46) against `ideal`, the
    final weights, and the observer's `observer_convergence_time` (`settling_time`).

    From the samples, or, where the trajectory has them (`simulate(..., integrals=True)`),
    from its integrals (`rmse_of_integral`, `energy_of_integral`; the energy's sampling
    step `sample_dt` is then required).
    """
    integrals = getattr(trajectory, "integrals", None)  # any object with a Trajectory's fields
    if integrals is not None:
        if sample_dt is None:
            raise ValueError("sample_dt: the energy's sampling step is needed with integrals")
        squared = integrals.squared_tracking_error
        if components is not None:
            squared = squared[..., components]
        duration = trajectory.ts[..., -1] - trajectory.ts[..., 0]
        out = {
            "rmse": rmse_of_integral(squared, duration),
            "energy": energy_of_integral(integrals.absolute_plant_input, sample_dt),
        }
    else:
        error = trajectory.tracking_error
        if components is not None:
            error = error[..., components]
        out = {"rmse": rmse(error), "energy": energy(trajectory.plant_input)}
    learner = trajectory.final_state.learner
    if learner is not None:
        out["final_critic_weights"] = learner.critic_weights
        out["final_actor_weights"] = learner.actor_weights
        if ideal is not None:
            out["critic_weight_error"] = weight_error(learner.critic_weights, ideal)
            out["actor_weight_error"] = weight_error(learner.actor_weights, ideal)
    if trajectory.final_state.observer is not None:
        out["observer_convergence_time"] = settling_time(
            trajectory.sample_ts, trajectory.estimation_error, settle_fraction
        )
    return out


__all__ = [
    "energy",
    "energy_of_integral",
    "rmse",
    "rmse_of_integral",
    "rmse_against_length",
    "settling_time",
    "trajectory_metrics",
    "weight_error",
]
