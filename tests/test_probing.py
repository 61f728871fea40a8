"""Probing signals: the thesis's (3.43) and sums of sinusoid products against their
formulas, switched off exactly at t_off."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from robust_adp import probing

from . import _arm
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


def test_sinusoid_products_with_phases_and_powers_are_their_closed_form():
    """`n(t) = 2 sin(3t)^2 cos(5t) + sin(t + 0.4)` and `-sin(2t - 1)^3 + 0.5 cos(7t)^2`:
    a cosine is a phase of pi/2, a power 0 pads the shorter terms."""
    half_pi = np.pi / 2
    signal = probing.SumOfSinusoidsProbing(
        amplitude=[[2.0, 1.0], [-1.0, 0.5]],
        frequency=[[[3.0, 5.0], [1.0, 0.0]], [[2.0, 0.0], [7.0, 0.0]]],
        phase=[[[0.0, half_pi], [0.4, 0.0]], [[-1.0, 0.0], [half_pi, 0.0]]],
        power=[[[2.0, 1.0], [1.0, 0.0]], [[3.0, 0.0], [2.0, 0.0]]],  # as TOML gives them
        t_off=4.0,
    )
    t = np.random.default_rng(8).uniform(0.0, 4.0, 50)
    expected = np.stack(
        [
            2 * np.sin(3 * t) ** 2 * np.cos(5 * t) + np.sin(t + 0.4),
            -(np.sin(2 * t - 1) ** 3) + 0.5 * np.cos(7 * t) ** 2,
        ],
        axis=1,
    )
    np.testing.assert_allclose(jax.vmap(signal)(jnp.asarray(t)), expected, rtol=1e-13, atol=1e-14)
    assert jnp.issubdtype(signal.power.dtype, jnp.integer)


def test_sinusoids_with_phases_one_factor_per_term():
    signal = probing.SumOfSinusoidsProbing(
        amplitude=[[1.0, 0.5]], frequency=[[3.0, 7.0]], phase=[[0.3, -2.0]], t_off=2.0
    )
    for t in (0.0, 0.4, 1.9):
        expected = np.sin(3 * t + 0.3) + 0.5 * np.sin(7 * t - 2.0)
        np.testing.assert_allclose(signal(t), [expected], rtol=1e-13, atol=1e-15)


def test_sinusoid_products_write_the_thesis_arm_probing():
    """(3.43) as products: `sin(w1 t)^2 cos(w2 t)` is powers (2, 1), phases (0, pi/2)."""
    half_pi = np.pi / 2
    signal = probing.SumOfSinusoidsProbing(
        amplitude=np.full((2, 3), 75.0),
        frequency=[
            [[-29.0, 28.0], [-19.0, 22.0], [20.0, 16.0]],
            [[29.0, 27.0], [23.0, 19.0], [16.0, 15.0]],
        ],
        phase=np.broadcast_to([0.0, half_pi], (2, 3, 2)),
        power=[[[2, 1], [2, 1], [1, 1]], [[2, 1], [2, 1], [1, 1]]],
        t_off=T_OFF,
    )
    t = jnp.asarray(np.random.default_rng(9).uniform(0.0, 30.0, 60))
    thesis = probing.ThesisArmProbing(amplitude=75.0, t_off=T_OFF)
    np.testing.assert_allclose(jax.vmap(signal)(t), jax.vmap(thesis)(t), rtol=1e-12, atol=1e-11)


def test_sinusoid_products_switch_off_exactly_at_t_off_a_declared_jump_of_the_loop():
    signal = probing.SumOfSinusoidsProbing(
        amplitude=[[1.0], [2.0]],
        frequency=[[[1.0, 1.0]], [[2.0, 0.5]]],
        phase=[[[0.5, np.pi / 2]], [[0.2, 0.1]]],
        power=[[[2, 1]], [[1, 3]]],
        t_off=1.5,
    )
    for t in (1.5 - 1e-9, np.nextafter(1.5, 0.0)):
        expected = [
            np.sin(t + 0.5) ** 2 * np.cos(t),
            2 * np.sin(2 * t + 0.2) * np.sin(0.5 * t + 0.1) ** 3,
        ]
        np.testing.assert_allclose(signal(t), expected, rtol=1e-13)
        assert np.all(np.abs(expected) > 0.04)
    for t in (1.5, np.nextafter(1.5, 2.0), 1.6, 40.0):
        np.testing.assert_array_equal(signal(t), 0.0)
    loop = _arm.loop("arm_rise")
    loop = eqx.tree_at(lambda l: l.probing, loop, signal)
    np.testing.assert_array_equal(loop.jump_times(), [1.5])


def test_sinusoid_products_have_finite_gradients_where_a_padded_factor_vanishes():
    """A power-0 factor with `w = phi = 0` is `sin(0)^0 = 1`; its derivative is 0, not the
    `0 * sin(0)^-1 = nan` of a real exponent."""

    def value(frequency, phase):
        signal = probing.SumOfSinusoidsProbing(
            amplitude=[[1.0]], frequency=frequency, phase=phase, power=[[[1, 0]]], t_off=5.0
        )
        return signal(0.7)[0]

    frequency, phase = jnp.array([[[2.0, 0.0]]]), jnp.zeros((1, 1, 2))
    d_frequency, d_phase = jax.grad(value, argnums=(0, 1))(frequency, phase)
    np.testing.assert_allclose(d_frequency, [[[0.7 * np.cos(1.4), 0.0]]], rtol=1e-14)
    np.testing.assert_allclose(d_phase, [[[np.cos(1.4), 0.0]]], rtol=1e-14)


@pytest.mark.parametrize(
    "keys, message",
    [
        ({"power": [[[2.5]]]}, "power: must be whole numbers"),
        ({"power": [[[-1]]]}, "power: must be non-negative"),
        ({"phase": [[[0.0, 1.0]]]}, r"phase: must have shape \(1, 1, 1\) like frequency"),
        ({"frequency": [[[1.0]], [[2.0]]]}, "frequency: must have shape"),
        ({"amplitude": [1.0]}, "amplitude: must have shape"),
    ],
)
def test_sinusoids_reject_bad_fields(keys, message):
    table = {"amplitude": [[1.0]], "frequency": [[[1.0]]], "t_off": 1.0} | keys
    with pytest.raises(ValueError, match=message):
        probing.SumOfSinusoidsProbing(**table)


@pytest.mark.parametrize("dim, shape", [(None, ()), (2, (2,))])
def test_no_probing_is_zero_of_its_dimension_and_has_no_jumps(dim, shape):
    signal = probing.NoProbing(dim)
    assert signal(0.3).shape == shape
    np.testing.assert_array_equal(signal(0.3), 0.0)
    assert signal.jump_times().shape == (0,)
