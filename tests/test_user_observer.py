"""The nonlinear disturbance observer on a user's Euler-Lagrange plant, tracking through the
sliding variable beside RISE or time-varying RISE and the actor-critic.

With the sliding variable the observer's model is `s' = -M^-1 C s + M^-1 (u + Delta)`, and
the loop tells it every input the plant receives, so `Delta` is the lumped uncertainty
`f + d` of (3.6) written out by `lumped_uncertainty`. Expected values: that closed form
(against the loop's `observed_uncertainty`, a JVP of the error coordinates), the estimation
error's equation `e' = Delta' - H e` with `H = dP/dX G_d` (Theorem 2.2), and the bound it
gives.
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import robust_adp as radp
from robust_adp import observers

from . import _arm, test_vessel
from ._user_plants import three_link_mass_matrix
from .test_user_systems_scipy import (
    ARM3,
    PENDULUM,
    pendulum_loop,
    three_link_loop,
)

T1 = 4.0
SAMPLE_DT = 1e-3
TIGHT = _arm.solver(solver="tsit5", rtol=1e-8, atol=1e-8)
PENDULUM_SCALE = 200.0  # H = scale for the pendulum's L = m l^2
ARM3_SCALE = 100.0


def with_observer(loop: radp.ClosedLoop, scale: float, matrix) -> radp.ClosedLoop:
    """`P(X) = scale L s`, `s = X[n:2n]`."""
    n = loop.initial.q.shape[0]
    gain = observers.LinearObserverGain(scale=scale, matrix=matrix, start=n)
    ndo = observers.NonlinearDisturbanceObserver(gain=gain, initial_estimate=np.zeros(n))
    return eqx.tree_at(lambda lp: lp.observer, loop, ndo)


def pendulum_with_observer() -> radp.ClosedLoop:
    inertia = PENDULUM["m"] * PENDULUM["l"] ** 2
    return with_observer(pendulum_loop(), PENDULUM_SCALE, [[inertia]])


def three_link_with_observer(controller: str) -> radp.ClosedLoop:
    loop = three_link_loop(controller)
    nominal = np.asarray(three_link_mass_matrix(loop.initial.q, ARM3))
    return with_observer(loop, ARM3_SCALE, nominal)


LOOPS = {
    "pendulum": pendulum_with_observer,
    "three_link_tv_rise": lambda: three_link_with_observer("tv_rise"),
}
# The three-link runs are the slow ones: CI runs them with `-m ci`.
CASES = [
    "pendulum",
    pytest.param("three_link_tv_rise", marks=[pytest.mark.slow, pytest.mark.ci]),
]

simulate = eqx.filter_jit(radp.simulate)


@functools.cache
def run(name: str, observed: bool = True) -> radp.Trajectory:
    loop = LOOPS[name]()
    if not observed:
        loop = eqx.tree_at(lambda lp: lp.observer, loop, observers.NoObserver())
    traj = simulate(loop, T1, **TIGHT, output_dt=SAMPLE_DT, sample_dt=SAMPLE_DT)
    assert bool(traj.ok)
    return traj


@eqx.filter_jit
def along(loop: radp.ClosedLoop, ts, states):
    """At each state: the observed uncertainty, the closed form (3.6), the loop's signals and
    `H = dP/dX G_d`."""

    def one(t, state):
        signals = loop.signals(t, state)
        errors = loop.error_system(loop.model, state.plant, loop.reference, state.reference)
        return (
            loop.observed_uncertainty(t, state),
            signals.lumped_uncertainty,
            signals,
            loop.observer.gain_matrix(errors),
        )

    return jax.vmap(one)(ts, states)


@pytest.mark.parametrize("name", CASES)
def test_the_observed_uncertainty_is_the_lumped_uncertainty_of_the_sliding_variable(name):
    """Along the closed loop (model = plant), `G_d^+ (X' - F - G_u u)` equals `f + d`
    (3.6) evaluated from the true plant: two independent routes to the same `Delta`."""
    traj = run(name)
    observed, lumped, _, _ = along(LOOPS[name](), traj.ts, traj.states)
    scale = np.abs(lumped).max()
    assert scale > 1.0
    np.testing.assert_allclose(observed, lumped, rtol=0, atol=1e-10 * scale)


@pytest.mark.parametrize("name", CASES)
def test_the_estimation_error_obeys_its_equation_and_converges(name):
    """`Delta_hat' = H e` with `e = Delta - Delta_hat` (Theorem 2.2), so after the initial
    transient `|e| <= max|Delta'| / lambda_min(H_sym)`; the metric samples are this `e`."""
    loop = LOOPS[name]()
    traj = run(name)
    _, lumped, signals, gain = along(loop, traj.ts, traj.states)
    error = np.asarray(lumped - signals.disturbance_estimate)
    np.testing.assert_array_equal(traj.sample_ts, traj.ts)
    np.testing.assert_allclose(traj.estimation_error, error, atol=1e-9 * np.abs(lumped).max())
    symmetric = 0.5 * (gain + np.swapaxes(gain, 1, 2))
    lam_min = np.linalg.eigvalsh(symmetric)[:, 0].min()
    assert lam_min > 0.5 * (PENDULUM_SCALE if name == "pendulum" else ARM3_SCALE)
    # Delta_hat' = H e, integrated by the trapezoidal rule over each 1 ms sample interval.
    estimate = np.asarray(signals.disturbance_estimate)
    rate = np.einsum("tij,tj->ti", gain, error)
    residual = np.diff(estimate, axis=0) - 0.5 * SAMPLE_DT * (rate[1:] + rate[:-1])
    assert np.abs(residual).max() < 1e-2 * SAMPLE_DT * np.abs(rate).max()
    # The bound, from 10 time constants on.
    lumped_rate = np.gradient(np.asarray(lumped), SAMPLE_DT, axis=0)
    settled = traj.ts >= 10.0 / lam_min
    bound = np.linalg.norm(lumped_rate, axis=1).max() / lam_min
    assert np.linalg.norm(error[settled], axis=1).max() <= bound
    # Over the second half the estimate is Delta to a percent.
    half = traj.ts >= T1 / 2
    assert np.sqrt(np.mean(error[half] ** 2)) < 1e-2 * np.sqrt(
        np.mean(np.asarray(lumped)[half] ** 2)
    )


@pytest.mark.parametrize("name", CASES)
def test_the_observer_compensation_shrinks_the_tracking_error(name):
    """The observer cancels most of `f + d`, so the loop tracks better with it than the same
    loop without it (the RMSE of the second half)."""
    half = slice(len(run(name).sample_ts) // 2, None)
    with_ndo = radp.metrics.rmse(run(name).tracking_error[half])
    without = radp.metrics.rmse(run(name, observed=False).tracking_error[half])
    assert float(with_ndo) < 0.7 * float(without)
    # Without an observer there is no estimate, and no estimation error either.
    np.testing.assert_array_equal(run(name, observed=False).estimation_error, 0.0)


def test_the_vessels_observed_uncertainty_is_its_disturbance():
    """The vessel's model is its plant and nothing else enters, so `Delta` is `d` itself."""
    loop, traj = test_vessel.loop(test_vessel.NDO), test_vessel.short_run(test_vessel.NDO)
    ts, states = traj.ts[::100], jax.tree.map(lambda x: x[::100], traj.states)
    observed, _, signals, _ = along(loop, ts, states)
    np.testing.assert_allclose(
        observed, signals.disturbance, rtol=0, atol=1e-10 * np.abs(signals.disturbance).max()
    )
    assert jnp.abs(signals.disturbance).max() > 1.0
