"""The nonlinear disturbance observer's estimate and compensation on small hand-made systems
(the closed-loop comparisons with the SciPy implementation are in test_vessel and
test_closed_loop)."""

import jax.numpy as jnp
import numpy as np

from robust_adp import observers
from robust_adp.error_systems import ErrorSignals

from . import _nondegenerate

RNG = np.random.default_rng(8)
G_U = np.vstack([np.linalg.inv(np.array([[2.0, 0.3], [0.3, 1.5]])), np.zeros((2, 2))])


def _signals(disturbance_matrix):
    return ErrorSignals(
        state=jnp.asarray(RNG.normal(size=4)),
        drift=jnp.asarray(RNG.normal(size=4)),
        input_matrix=jnp.asarray(G_U),
        disturbance_matrix=jnp.asarray(disturbance_matrix),
        tracking_error=jnp.zeros(2),
        feedback=jnp.zeros(2),
        feedforward=jnp.zeros(2),
        input_map=jnp.eye(2),
    )


OBSERVER = observers.NonlinearDisturbanceObserver(
    gain=observers.LinearObserverGain(scale=3.0, matrix=[[1.0, 0.5], [-0.2, 2.0]], start=0),
    initial_estimate=[0.4, -0.1],
)


def test_matched_disturbance_is_cancelled_by_the_negative_estimate():
    """`G_d = G_u`: `d = -G_u^+ G_d = -I`, so `u = u_r - Delta_hat` (Theorem 4.1)."""
    estimate = jnp.array([1.5, -2.5])
    np.testing.assert_allclose(
        OBSERVER.compensation(_signals(G_U), estimate), -estimate, rtol=1e-13
    )


def test_compensation_cancels_the_matched_part_of_a_disturbance_input():
    """`G_d = G_u K`: the compensation `-K Delta_hat` makes `G_u u + G_d Delta_hat = 0`."""
    k = np.array([[2.0, -1.0], [0.5, 0.25]])
    signals = _signals(G_U @ k)
    estimate = jnp.array([0.7, 1.9])
    compensation = OBSERVER.compensation(signals, estimate)
    np.testing.assert_allclose(compensation, -k @ np.asarray(estimate), rtol=1e-12)
    np.testing.assert_allclose(G_U @ compensation + G_U @ k @ estimate, 0.0, atol=1e-12)


def test_estimate_starts_at_the_initial_estimate_and_is_y_plus_p():
    signals = _signals(G_U)
    state = OBSERVER.init(signals)
    np.testing.assert_allclose(OBSERVER.estimate(signals, state), [0.4, -0.1], atol=1e-14)
    p = 3.0 * np.array([[1.0, 0.5], [-0.2, 2.0]]) @ np.asarray(signals.state[:2])
    y = observers.NDOState(y=jnp.array([0.25, -4.0]))
    np.testing.assert_allclose(OBSERVER.estimate(signals, y), [0.25, -4.0] + p, rtol=1e-13)


def test_internal_state_rate_is_minus_dp_dx_times_the_model_rate():
    """`y' = -dP/dX (F + G_u u + G_d (y + P))` (2.35) with `dP/dX = 3 [L 0]` here."""
    signals = _signals(G_U)
    control = jnp.array([0.3, -1.2])
    state = observers.NDOState(y=jnp.array([2.0, 0.5]))
    estimate = np.asarray(OBSERVER.estimate(signals, state))
    rate = np.asarray(signals.drift) + G_U @ np.asarray(control) + G_U @ estimate
    dp = np.hstack([3.0 * np.array([[1.0, 0.5], [-0.2, 2.0]]), np.zeros((2, 2))])
    np.testing.assert_allclose(
        OBSERVER.vector_field(signals, control, state).y, -dp @ rate, rtol=1e-12
    )


def test_linear_gain_reads_its_block_of_the_state():
    gain = observers.LinearObserverGain(scale=2.0, matrix=[[1.0, 3.0], [0.5, -1.0]], start=2)
    x = jnp.array([10.0, 20.0, 1.5, -2.0, 7.0])
    matrix = np.array([[1.0, 3.0], [0.5, -1.0]])
    np.testing.assert_allclose(gain(x), 2.0 * matrix @ np.array([1.5, -2.0]), rtol=1e-14)
    expected = np.zeros((2, 5))
    expected[:, 2:4] = 2.0 * matrix
    np.testing.assert_allclose(gain.jacobian(x), expected, rtol=1e-14)


# --- G_d unlike G_u (the shipped error systems all have G_d = G_u) ----------------------------


def test_the_internal_rate_uses_g_u_for_the_control_and_g_d_for_the_estimate():
    """`y' = -dP/dX (F + G_u u + G_d (y + P))` (2.35) with `G_d` (5 x 3) unlike `G_u` (5 x 2)
    and `P = scale L X[1:4]`, `L` neither symmetric nor diagonal."""
    signals = _nondegenerate.observer_signals(seed=1)
    observer = _nondegenerate.OBSERVER
    control = np.array([0.8, -1.9])
    state = observers.NDOState(y=jnp.array([1.5, -0.4, 2.2]))
    x = np.asarray(signals.state)
    p = _nondegenerate.GAIN_SCALE * _nondegenerate.GAIN_MATRIX @ x[1:4]
    rate = (
        np.asarray(signals.drift)
        + _nondegenerate.G_U @ control
        + _nondegenerate.G_D @ (np.asarray(state.y) + p)
    )
    expected = -_nondegenerate.gain_jacobian() @ rate
    ours = observer.vector_field(signals, jnp.asarray(control), state).y
    np.testing.assert_allclose(ours, expected, rtol=1e-12, atol=1e-12)


def test_the_gain_matrix_is_dp_dx_times_g_d():
    """`H = dP/dX G_d` (Theorem 2.2): 3 x 3 here, where `dP/dX G_u` would be 3 x 2."""
    signals = _nondegenerate.observer_signals(seed=2)
    expected = _nondegenerate.gain_jacobian() @ _nondegenerate.G_D
    np.testing.assert_allclose(
        _nondegenerate.OBSERVER.gain_matrix(signals), expected, rtol=1e-13, atol=1e-13
    )


def test_the_compensation_is_minus_the_pseudo_inverse_of_g_u_times_g_d():
    """`d = -G_u^+ G_d` (Theorem 4.1) with `G_d` outside the range of `G_u`: the least-squares
    cancellation, `G_u' (G_u u + G_d Delta_hat) = 0`."""
    signals = _nondegenerate.observer_signals(seed=3)
    estimate = np.array([0.9, -2.1, 0.35])
    compensation = np.asarray(_nondegenerate.OBSERVER.compensation(signals, jnp.asarray(estimate)))
    expected = -np.linalg.pinv(_nondegenerate.G_U) @ _nondegenerate.G_D @ estimate
    np.testing.assert_allclose(compensation, expected, rtol=1e-12, atol=1e-12)
    residual = _nondegenerate.G_U @ compensation + _nondegenerate.G_D @ estimate
    np.testing.assert_allclose(_nondegenerate.G_U.T @ residual, 0.0, atol=1e-12)


def test_the_initial_estimate_is_read_at_the_initial_state():
    """`y(0) = Delta_hat(0) - P(X(0))` with `P` on `X[1:4]`."""
    signals = _nondegenerate.observer_signals(seed=4)
    state = _nondegenerate.OBSERVER.init(signals)
    x = np.asarray(signals.state)
    p = _nondegenerate.GAIN_SCALE * _nondegenerate.GAIN_MATRIX @ x[1:4]
    np.testing.assert_allclose(state.y, np.array([0.3, -0.7, 1.1]) - p, rtol=1e-13)
    np.testing.assert_allclose(
        _nondegenerate.OBSERVER.estimate(signals, state), [0.3, -0.7, 1.1], atol=1e-13
    )
