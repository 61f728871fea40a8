"""Probing signals: the thesis's (3.43) against its formula, switched off exactly at t_off."""

import jax
import jax.numpy as jnp
import numpy as np

from robust_adp import probing

from . import scipy_reference as ref

T_OFF = 25.0


def test_thesis_arm_probing_is_3_43_before_the_switch_off_and_zero_from_it():
    signal = probing.ThesisArmProbing(amplitude=75.0, t_off=T_OFF)
    rng = np.random.default_rng(4)
    before = np.concatenate([rng.uniform(0.0, T_OFF, 40), [0.0, 1e-3, T_OFF - 1e-9]])
    ours = jax.vmap(signal)(jnp.asarray(before))
    theirs = np.stack([ref.arm_probing(t, 75.0) for t in before])
    np.testing.assert_allclose(ours, theirs, rtol=1e-12, atol=1e-11)
    assert float(jnp.max(jnp.abs(ours))) > 100.0
    after = np.concatenate([[T_OFF, T_OFF + 1e-9], rng.uniform(T_OFF, 60.0, 20)])
    np.testing.assert_array_equal(jax.vmap(signal)(jnp.asarray(after)), 0.0)
    np.testing.assert_array_equal(signal.jump_times(), [T_OFF])


def test_sum_of_sinusoids_probing_sums_each_channel_and_switches_off():
    amplitude = np.array([[1.0, 0.5], [2.0, -3.0]])
    frequency = np.array([[3.0, 7.0], [1.5, 11.0]])
    signal = probing.SumOfSinusoidsProbing(amplitude=amplitude, frequency=frequency, t_off=2.0)
    for t in (0.0, 0.3, 1.7, 1.999):
        expected = [
            amplitude[0, 0] * np.sin(3.0 * t) + amplitude[0, 1] * np.sin(7.0 * t),
            amplitude[1, 0] * np.sin(1.5 * t) + amplitude[1, 1] * np.sin(11.0 * t),
        ]
        np.testing.assert_allclose(signal(t), expected, rtol=1e-13, atol=1e-15)
    for t in (2.0, 2.5, 10.0):
        np.testing.assert_array_equal(signal(t), 0.0)
    np.testing.assert_array_equal(signal.jump_times(), [2.0])
