"""The disturbances against their formulas, at frequencies other than 1 and phases other than
0 (the shipped configs use frequency 1, where `sin(w t)` and `sin(t)` cannot be told apart)."""

import jax.numpy as jnp
import numpy as np
import pytest

from robust_adp import disturbances, plants

TIMES = np.array([0.0, 0.37, 1.9, 7.25])


def test_sinusoidal_disturbance_is_amplitude_sin_frequency_t_plus_phase():
    amplitude, frequency, phase = [2.0, -0.5, 7.0], [0.3, 2.5, 11.0], [0.0, 1.2, -2.0]
    d = disturbances.SinusoidalDisturbance(amplitude, frequency, phase)
    for t in TIMES:
        expected = np.array(amplitude) * np.sin(np.array(frequency) * t + np.array(phase))
        np.testing.assert_allclose(d(t, None), expected, rtol=1e-14, atol=1e-15)


def test_vessel_disturbance_adds_the_earth_frame_velocity_times_its_gain():
    """`Delta = a sin(w t + phi) + k R(psi) nu` (4.27) at a heading other than 0."""
    amplitude, frequency, phase = [12.0, 2.0, 0.7], [0.5, 1.7, 3.0], [1.2, 0.5, -0.4]
    d = disturbances.VesselDisturbance(amplitude, frequency, phase, velocity_gain=1.5)
    state = plants.VesselState(eta=jnp.array([3.0, -1.0, 0.8]), nu=jnp.array([1.2, -0.4, 0.3]))
    psi = 0.8
    rotation = np.array(
        [[np.cos(psi), -np.sin(psi), 0.0], [np.sin(psi), np.cos(psi), 0.0], [0.0, 0.0, 1.0]]
    )
    for t in TIMES:
        expected = np.array(amplitude) * np.sin(np.array(frequency) * t + np.array(phase))
        expected += 1.5 * rotation @ np.asarray(state.nu)
        np.testing.assert_allclose(d(t, state), expected, rtol=1e-13, atol=1e-14)


@pytest.mark.parametrize("dim, shape", [(None, ()), (1, (1,)), (3, (3,))])
def test_zero_disturbance_has_its_dimension(dim, shape):
    value = disturbances.ZeroDisturbance(dim)(0.4, None)
    assert value.shape == shape
    np.testing.assert_array_equal(value, 0.0)
