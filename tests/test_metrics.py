"""The metrics (3.44)-(3.46) and the observer's settling time against plain NumPy, on samples
drawn at random (the expected values are written out here, never taken from `metrics`)."""

import dataclasses

import jax.numpy as jnp
import numpy as np
import pytest

from robust_adp import metrics
from robust_adp.learning import ActorCriticState
from robust_adp.observers import NDOState

RNG = np.random.default_rng(2026)
ERROR = RNG.normal(size=(501, 3)) * np.array([0.5, 2.0, 0.1])
INPUT = RNG.normal(scale=40.0, size=(501, 2))


def test_rmse_is_the_root_mean_over_samples_of_the_summed_squared_components():
    expected = np.sqrt(np.mean(ERROR[:, 0] ** 2 + ERROR[:, 1] ** 2 + ERROR[:, 2] ** 2))
    assert float(metrics.rmse(jnp.asarray(ERROR))) == pytest.approx(expected, rel=1e-13)
    # Batched over variants (leading axis), one RMSE each.
    batch = np.stack([ERROR, 2 * ERROR])
    np.testing.assert_allclose(metrics.rmse(jnp.asarray(batch)), [expected, 2 * expected])


def test_energy_is_the_sum_of_absolute_inputs_over_samples_and_channels():
    expected = sum(abs(INPUT[j, i]) for j in range(INPUT.shape[0]) for i in range(2))
    assert float(metrics.energy(jnp.asarray(INPUT))) == pytest.approx(expected, rel=1e-13)
    batch = np.stack([INPUT, -3 * INPUT])
    np.testing.assert_allclose(metrics.energy(jnp.asarray(batch)), [expected, 3 * expected])


def test_weight_error_is_the_euclidean_norm():
    weights, ideal = RNG.normal(size=8), RNG.normal(size=8)
    expected = np.sqrt(np.sum((weights - ideal) ** 2))
    assert float(metrics.weight_error(weights, ideal)) == pytest.approx(expected, rel=1e-14)


def test_rmse_against_length_is_the_rmse_of_every_prefix():
    ours = np.asarray(metrics.rmse_against_length(jnp.asarray(ERROR)))
    for k in (1, 2, 17, 250, 501):
        assert ours[k - 1] == pytest.approx(np.sqrt(np.mean(np.sum(ERROR[:k] ** 2, 1))))


def test_settling_time_is_the_first_sample_after_the_last_excursion():
    ts = np.linspace(0.0, 1.0, 11)
    norm = np.array([10.0, 8.0, 0.4, 0.6, 0.3, 0.2, 0.55, 0.1, 0.1, 0.05, 0.01])
    error = np.stack([norm, np.zeros_like(norm)], axis=1)
    # Above 5 % of 10 = 0.5 last at index 6: settled from index 7 on.
    assert float(metrics.settling_time(ts, error, 0.05)) == pytest.approx(0.7)
    assert float(metrics.settling_time(ts, error, 0.03)) == pytest.approx(0.7)
    # Never settles below 0.1 %: the last sample is still above.
    assert float(metrics.settling_time(ts, error, 0.0001)) == np.inf


@dataclasses.dataclass
class _Samples:
    """The fields of a `Trajectory` that `trajectory_metrics` reads."""

    tracking_error: jnp.ndarray
    plant_input: jnp.ndarray
    sample_ts: jnp.ndarray
    estimation_error: jnp.ndarray
    final_state: object


@dataclasses.dataclass
class _Final:
    learner: object
    observer: object


@pytest.mark.parametrize("components", [None, [1], [0, 2], [2, 0]])
def test_trajectory_metrics_select_the_error_components(components):
    wc, wa, ideal = RNG.normal(size=(3, 12))
    ts = np.linspace(0.0, 0.5, 501)
    estimation = np.exp(-10 * ts)[:, None] * np.array([1.0, -2.0, 0.5])
    samples = _Samples(
        tracking_error=jnp.asarray(ERROR),
        plant_input=jnp.asarray(INPUT),
        sample_ts=jnp.asarray(ts),
        estimation_error=jnp.asarray(estimation),
        final_state=_Final(
            learner=ActorCriticState(
                critic_weights=jnp.asarray(wc),
                actor_weights=jnp.asarray(wa),
                covariance=jnp.eye(12),
            ),
            observer=NDOState(y=jnp.zeros(3)),
        ),
    )
    out = metrics.trajectory_metrics(
        samples,
        components=None if components is None else np.asarray(components),
        ideal=jnp.asarray(ideal),
        settle_fraction=0.05,
    )
    chosen = ERROR if components is None else ERROR[:, components]
    assert float(out["rmse"]) == pytest.approx(np.sqrt(np.mean(np.sum(chosen**2, 1))), rel=1e-13)
    assert float(out["energy"]) == pytest.approx(np.abs(INPUT).sum(), rel=1e-13)
    assert float(out["critic_weight_error"]) == pytest.approx(np.linalg.norm(wc - ideal))
    assert float(out["actor_weight_error"]) == pytest.approx(np.linalg.norm(wa - ideal))
    np.testing.assert_array_equal(out["final_critic_weights"], wc)
    np.testing.assert_array_equal(out["final_actor_weights"], wa)
    # |e(t)| = |e(0)| exp(-10 t) falls to 5 % at t = ln(20) / 10, on the 1 ms grid.
    expected = np.ceil(np.log(20) / 10 / 1e-3) * 1e-3
    assert float(out["observer_convergence_time"]) == pytest.approx(expected, abs=1e-12)


# --- At the boundaries: an error exactly at its threshold, other fractions -------------------


def test_an_error_exactly_at_the_threshold_has_settled():
    """`|error| <= fraction |error(0)|` counts as settled. The norms are exact (components
    `3n, 4n` of norm `5n`, binary fractions), so some land on the threshold exactly."""
    ts = np.array([0.0, 0.5, 1.0, 1.5, 2.0, 2.5])
    norm = np.array([8.0, 4.0, 2.0, 1.0, 2.0, 0.5])
    error = np.stack([3 * norm, 4 * norm], axis=1)
    assert float(metrics.settling_time(ts, error, 0.25)) == 1.0  # at 25 % from 1.0 s on
    assert float(metrics.settling_time(ts, error, 0.125)) == 2.5  # above 12.5 % at 2.0 s
    assert float(metrics.settling_time(ts, error, 0.0625)) == 2.5  # at 6.25 % at 2.5 s
    assert float(metrics.settling_time(ts, error, 0.03125)) == np.inf


def test_the_observer_convergence_time_uses_the_fraction_it_is_given():
    ts = np.linspace(1.0, 2.0, 1001)  # from t0 = 1
    estimation = np.exp(-8 * (ts - 1.0))[:, None] * np.array([1.5, -0.5])
    samples = _Samples(
        tracking_error=jnp.zeros((1001, 3)),
        plant_input=jnp.zeros((1001, 2)),
        sample_ts=jnp.asarray(ts),
        estimation_error=jnp.asarray(estimation),
        final_state=_Final(learner=None, observer=NDOState(y=jnp.zeros(2))),
    )
    for fraction in (0.3, 0.025):
        out = metrics.trajectory_metrics(samples, settle_fraction=fraction)
        expected = 1.0 + np.ceil(np.log(1 / fraction) / 8 / 1e-3) * 1e-3
        assert float(out["observer_convergence_time"]) == pytest.approx(expected, abs=1e-12)
    assert "critic_weight_error" not in metrics.trajectory_metrics(samples)


# --- Windows and integral forms ------------------------------------------------------------


def test_a_windowed_rmse_averages_over_the_samples_inside_the_window_its_ends_included():
    """Samples every 0.1 s on [0, 1]; the window [0.3, 0.6] keeps the 4 samples 0.3 ... 0.6
    (both ends on the grid, whatever their rounding), and the RMSE is theirs alone."""
    ts = np.arange(11) * 0.1
    error = np.stack([ts, 2.0 - ts], axis=1) + RNG.normal(size=(11, 2))
    mask = metrics.window_mask(jnp.asarray(ts), (0.3, 0.6))
    np.testing.assert_array_equal(np.flatnonzero(mask), [3, 4, 5, 6])
    inside = error[3:7]
    expected = np.sqrt(np.mean(np.sum(inside**2, axis=1)))
    got = metrics.rmse(jnp.asarray(error), mask=mask)
    assert float(got) == pytest.approx(expected, rel=1e-13)
    # Every reduction divides by the samples kept.
    per_component = np.mean(inside**2, axis=0)
    assert float(metrics.rmse(jnp.asarray(error), reduction="sum", mask=mask)) == pytest.approx(
        np.sum(np.sqrt(per_component)), rel=1e-13
    )


def test_the_integral_forms_of_rmse_and_energy_are_their_closed_forms():
    """`e(t) = (t, 1)` on [t0, t1] = [2, 5] with samples every 0.01 s: the integral of
    |e|^2 is (t1^3 - t0^3) / 3 + (t1 - t0) = 42, over T = 3 s; `|tau| = (1, 2)` integrates to
    (3, 6), which is sum |tau| / dt = 900 in the sampled energy's units."""
    t0, t1, dt = 2.0, 5.0, 0.01
    squared = jnp.asarray([(t1**3 - t0**3) / 3.0, t1 - t0])
    assert float(metrics.rmse_of_integral(squared, t1 - t0)) == pytest.approx(
        np.sqrt(42.0 / 3.0), rel=1e-13
    )
    assert float(metrics.energy_of_integral(jnp.asarray([3.0, 6.0]), dt)) == pytest.approx(
        900.0, rel=1e-13
    )


def test_trajectory_metrics_from_integrals_take_the_runs_own_length():
    """A run from t0 = 2 to t1 = 5 with its integrals: the RMSE divides by 3 s, not by 5."""

    @dataclasses.dataclass
    class _Integrals:
        squared_tracking_error: jnp.ndarray
        absolute_plant_input: jnp.ndarray

    @dataclasses.dataclass
    class _Run:
        ts: jnp.ndarray
        integrals: _Integrals
        final_state: object

    run = _Run(
        ts=jnp.linspace(2.0, 5.0, 31),
        integrals=_Integrals(jnp.asarray([39.0, 3.0]), jnp.asarray([3.0, 6.0])),
        final_state=_Final(learner=None, observer=None),
    )
    out = metrics.trajectory_metrics(run, sample_dt=0.01)
    assert float(out["rmse"]) == pytest.approx(np.sqrt(42.0 / 3.0), rel=1e-13)
    assert float(out["energy"]) == pytest.approx(900.0, rel=1e-13)
