"""Performance metrics: pure functions of a trajectory's samples.

Thesis: eq. (3.44) RMSE, (3.45) energy, (3.46) weight convergence error.
"""

import jax.numpy as jnp

from ._custom_types import Array

# How `rmse` combines the error components (the columns of the samples).
RMSE_REDUCTIONS = ("norm", "mean", "sum")


def rmse(tracking_error: Array, *, reduction: str = "norm", mask: Array | None = None) -> Array:
    """The RMS of `tracking_error` (samples in rows, components in columns) over its samples.

    With `m_j = 1/N sum_i e_j(i)^2`, the mean square of component `j` over the `N` samples:

    - `"norm"` (the default): `sqrt(sum_j m_j) = sqrt(1/N sum_i |e(i)|^2)`, the RMS of the
      error vector's Euclidean norm, as (3.44) is printed;
    - `"mean"`: `sqrt(1/n sum_j m_j)`, the RMS over samples and components alike (`"norm"`
      divided by `sqrt(n)` for `n` components);
    - `"sum"`: `sum_j sqrt(m_j)`, the sum of the components' own RMS values.

    `mask` (one boolean per sample) keeps only the samples where it is true, and `N` counts
    those (`window_mask` makes one for a time window).

    Thesis: eq. (3.44) (the error summed over the joints, averaged over samples).
    """
    squared = tracking_error**2
    if mask is None:
        per_component = jnp.mean(squared, axis=-2)
    else:
        kept = mask[..., None]
        per_component = jnp.sum(jnp.where(kept, squared, 0.0), axis=-2) / jnp.sum(kept, axis=-2)
    return _combined(per_component, reduction)


def _combined(per_component: Array, reduction: str) -> Array:
    """The RMSE from each component's mean square, as `rmse`'s `reduction` says."""
    if reduction == "norm":
        return jnp.sqrt(jnp.sum(per_component, axis=-1))
    if reduction == "mean":
        return jnp.sqrt(jnp.mean(per_component, axis=-1))
    if reduction == "sum":
        return jnp.sum(jnp.sqrt(per_component), axis=-1)
    raise ValueError(f"reduction: must be one of {list(RMSE_REDUCTIONS)}, got {reduction!r}")


def window_mask(sample_ts: Array, window: tuple[float, float] | None) -> Array | None:
    """The samples at `window[0] <= t <= window[1]` (None for no window: every sample). The
    ends are matched to 1e-9 of the window's largest end, so that a window ending on a grid
    point keeps it whatever its rounding."""
    if window is None:
        return None
    start, stop = window
    slack = 1e-9 * max(1.0, abs(start), abs(stop))
    return (sample_ts >= start - slack) & (sample_ts <= stop + slack)


def energy(plant_input: Array) -> Array:
    """`E_T = sum_i sum_j |tau_i(j)|` over the samples `j` and the channels `i`.

    Thesis: eq. (3.45).
    """
    return jnp.sum(jnp.abs(plant_input), axis=(-2, -1))


def rmse_of_integral(squared_error_integral: Array, duration, *, reduction: str = "norm") -> Array:
    """`sqrt(1/T int |e|^2 dt)`: the RMSE (3.44) in continuous time, from the integral of
    the squared error over a run of length `T` (per component, in its last axis), its
    components combined as `rmse`'s `reduction` says. The sampled RMSE tends to it as the
    sampling step falls (they differ by the sampling's own error: its endpoint terms and the
    sum's quadrature error)."""
    duration = jnp.asarray(duration)[..., None]
    return _combined(squared_error_integral / duration, reduction)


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
    trajectory,
    *,
    components=None,
    ideal=None,
    settle_fraction: float = 0.05,
    rmse_reduction: str = "norm",
    rmse_window: tuple[float, float] | None = None,
    sample_dt=None,
) -> dict[str, Array]:
    """The scalar metrics of one `Trajectory` (traceable; `jax.vmap` it over a batch).

    `rmse` (3.44) over the error `components` (all if None), combined as `rmse_reduction`
    says and over the samples inside `rmse_window` (all if None; see `rmse`), `energy`
    (3.45), and where the loop has them: `critic_weight_error`, `actor_weight_error` (3.46)
    against `ideal`, the final weights, and the observer's `observer_convergence_time`
    (`settling_time`).

    From the samples, or, where the trajectory has them (`simulate(..., integrals=True)`),
    from its integrals (`rmse_of_integral`, `energy_of_integral`; the energy's sampling
    step `sample_dt` is then required, and an `rmse_window` is refused: the integrals run
    over the whole run).
    """
    integrals = getattr(trajectory, "integrals", None)  # any object with a Trajectory's fields
    if integrals is not None:
        if sample_dt is None:
            raise ValueError("sample_dt: the energy's sampling step is needed with integrals")
        if rmse_window is not None:
            raise ValueError("rmse_window: the integrals run over the whole run; use samples")
        squared = integrals.squared_tracking_error
        if components is not None:
            squared = squared[..., components]
        duration = trajectory.ts[..., -1] - trajectory.ts[..., 0]
        out = {
            "rmse": rmse_of_integral(squared, duration, reduction=rmse_reduction),
            "energy": energy_of_integral(integrals.absolute_plant_input, sample_dt),
        }
    else:
        error = trajectory.tracking_error
        if components is not None:
            error = error[..., components]
        mask = window_mask(trajectory.sample_ts, rmse_window)
        out = {
            "rmse": rmse(error, reduction=rmse_reduction, mask=mask),
            "energy": energy(trajectory.plant_input),
        }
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
    "RMSE_REDUCTIONS",
    "energy",
    "energy_of_integral",
    "rmse",
    "rmse_of_integral",
    "rmse_against_length",
    "settling_time",
    "trajectory_metrics",
    "weight_error",
    "window_mask",
]
