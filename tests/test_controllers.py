import jax
import jax.numpy as jnp
import numpy as np
import pytest

from robust_adp import controllers

from . import scipy_reference as ref


def piecewise(x, k0, gamma, delta):
    """(2.30)/(2.31) written with the thesis's two branches."""
    with np.errstate(divide="ignore"):
        return np.where(np.abs(x) > delta, k0 * np.abs(x) ** (gamma - 1), k0 * delta ** (gamma - 1))


TV = controllers.TimeVaryingRISE(
    ks0=[200.0, 200.0],
    gamma1=0.96,
    delta1=0.05,
    alpha0=[5.0, 80.0],
    gamma2=1.6,
    delta2=2.81,
    beta=[5.0, 5.0],
)


@pytest.mark.parametrize("x", [-3.0, -0.06, -0.05, -0.01, 0.0, 0.02, 0.05, 0.051, 2.0, 30.0])
def test_proportional_gain_matches_2_30_on_both_sides_of_delta1(x):
    ours = TV.proportional_gain(jnp.array([x, x]))
    np.testing.assert_allclose(ours, piecewise(np.array([x, x]), 200.0, 0.96, 0.05), rtol=1e-14)


@pytest.mark.parametrize("x", [-10.0, -2.82, -2.81, -1.0, 0.0, 1.0, 2.81, 2.82, 10.0])
def test_integral_gain_matches_2_31_on_both_sides_of_delta2(x):
    ours = TV.integral_gain(jnp.array([x, x]))
    expected = piecewise(np.array([x, x]), np.array([5.0, 80.0]), 1.6, 2.81)
    np.testing.assert_allclose(ours, expected, rtol=1e-14)


def test_gains_are_continuous_at_the_thresholds():
    for delta, fn in ((0.05, TV.proportional_gain), (2.81, TV.integral_gain)):
        below, above = fn(jnp.full(2, delta * (1 - 1e-12))), fn(jnp.full(2, delta * (1 + 1e-12)))
        np.testing.assert_allclose(below, above, rtol=1e-9)


def test_rise_estimate_starts_at_zero_and_integrates_sign():
    rise = controllers.RISE(ks=[210.0, 210.0], alpha=[9.3, 149.0], beta=[5.0, 5.0])
    s0 = jnp.array([2.0, -1.0])
    state = rise.init(s0)
    estimate, derivative = rise(0.0, s0, state)
    np.testing.assert_allclose(estimate, 0.0)
    np.testing.assert_allclose(
        derivative.rho, 211 * jnp.array([9.3, 149.0]) * s0 + 5 * jnp.sign(s0)
    )
    without = controllers.RISE(
        ks=[210.0, 210.0], alpha=[9.3, 149.0], beta=[5.0, 5.0], subtract_initial=False
    )
    np.testing.assert_allclose(without(0.0, s0, state)[0], 211 * s0)


def test_time_varying_rise_estimate_and_alpha_argument():
    s0 = jnp.array([0.5, -4.0])
    state = TV.init(s0)
    np.testing.assert_allclose(TV(0.0, s0, state)[0], 0.0, atol=1e-12)
    s = jnp.array([3.0, 0.01])
    state = controllers.TimeVaryingRISEState(
        rho=jnp.zeros(2), feedback_integral=jnp.array([4.0, -0.5]), feedback0=s0
    )
    _, on_integral = TV(0.0, s, state)
    printed = controllers.TimeVaryingRISE(**{**TV.__dict__, "alpha_argument": "error"})
    _, on_error = printed(0.0, s, state)
    a_int = piecewise(np.array([4.0, -0.5]), np.array([5.0, 80.0]), 1.6, 2.81)
    a_err = piecewise(np.asarray(s), np.array([5.0, 80.0]), 1.6, 2.81)
    np.testing.assert_allclose(on_integral.rho, 201 * a_int * s + 5 * np.sign(s), rtol=1e-13)
    np.testing.assert_allclose(on_error.rho, 201 * a_err * s + 5 * np.sign(s), rtol=1e-13)
    np.testing.assert_array_equal(on_integral.feedback_integral, s)


def test_smoothed_sign_has_gradient_and_exact_sign_does_not():
    smooth = jax.grad(lambda x: controllers.sign(x, jnp.array(0.1)))(0.05)
    exact = jax.grad(lambda x: controllers.sign(x, jnp.array(0.0)))(0.05)
    assert float(smooth) == pytest.approx(10 * (1 - np.tanh(0.5) ** 2))
    assert float(exact) == 0.0


RISE = controllers.RISE(ks=[210.0, 240.0], alpha=[9.3, 149.0], beta=[5.0, 5.0])
RANDOM = np.random.default_rng(31)
# Sliding variables, initial values, rho and integrals of s away from each other and from
# the thresholds delta1 = 0.05 and delta2 = 2.81 on both sides.
S = RANDOM.normal(scale=2.0, size=(16, 2)) * RANDOM.choice([0.01, 1.0], size=(16, 2))
S0 = RANDOM.normal(scale=5.0, size=(16, 2))
RHO = RANDOM.normal(scale=30.0, size=(16, 2))
INTEGRAL = RANDOM.normal(scale=3.0, size=(16, 2))


@pytest.mark.parametrize("subtract_initial", [True, False])
def test_rise_estimate_and_rho_rate_away_from_the_initial_error(subtract_initial):
    rise = controllers.RISE(**{**RISE.__dict__, "subtract_initial": subtract_initial})
    reference = ref.arm_loop(
        controller="rise", ks=(210.0, 240.0), subtract_initial=subtract_initial
    ).controller
    for s, s0, rho in zip(S, S0, RHO, strict=True):
        estimate, derivative = rise(0.0, s, controllers.RISEState(rho=rho, feedback0=s0))
        eps, drho = reference(s, s0, rho, None)
        np.testing.assert_allclose(estimate, eps, rtol=1e-13, atol=1e-12)
        np.testing.assert_allclose(derivative.rho, drho, rtol=1e-13, atol=1e-12)


@pytest.mark.parametrize("alpha_argument", ["integral", "s"])
@pytest.mark.parametrize("subtract_initial", [True, False])
def test_time_varying_rise_estimate_away_from_the_initial_error(alpha_argument, subtract_initial):
    """(3.27)-(3.28) at s != s(0), where the (Ks(s) + 1) s and (Ks(s(0)) + 1) s(0) terms
    no longer cancel."""
    tv = controllers.TimeVaryingRISE(
        **{
            **TV.__dict__,
            "alpha_argument": "integral" if alpha_argument == "integral" else "error",
            "subtract_initial": subtract_initial,
        }
    )
    reference = ref.arm_loop(
        controller="tv_rise", alpha_argument=alpha_argument, subtract_initial=subtract_initial
    ).controller
    for s, s0, rho, integral in zip(S, S0, RHO, INTEGRAL, strict=True):
        state = controllers.TimeVaryingRISEState(rho=rho, feedback_integral=integral, feedback0=s0)
        estimate, derivative = tv(0.0, s, state)
        eps, drho = reference(s, s0, rho, integral)
        np.testing.assert_allclose(estimate, eps, rtol=1e-13, atol=1e-12)
        np.testing.assert_allclose(derivative.rho, drho, rtol=1e-13, atol=1e-12)
        np.testing.assert_array_equal(derivative.feedback_integral, s)


@pytest.mark.parametrize("controller", ["rise", "tv_rise"])
def test_a_smooth_sign_of_the_given_width_replaces_sgn_in_the_rho_rate(controller):
    """`rho' = ... + beta tanh(s / sign_width)` with `sign_width = 0.3` (the shipped configs
    use 0, the exact sgn)."""
    width, beta = 0.3, np.array([5.0, 2.5])
    if controller == "rise":
        smooth = controllers.RISE(ks=[210.0, 240.0], alpha=[9.3, 149.0], beta=beta,
                                  sign_width=width)  # fmt: skip
        reference = ref.arm_loop(controller="rise", ks=(210.0, 240.0), beta=beta).controller
    else:
        smooth = controllers.TimeVaryingRISE(**{**TV.__dict__, "beta": beta, "sign_width": width})
        reference = ref.arm_loop(controller="tv_rise", beta=beta).controller
    for s, s0, rho, integral in zip(S, S0, RHO, INTEGRAL, strict=True):
        if controller == "rise":
            state = controllers.RISEState(rho=rho, feedback0=s0)
        else:
            state = controllers.TimeVaryingRISEState(
                rho=rho, feedback_integral=integral, feedback0=s0
            )
        _, derivative = smooth(0.0, s, state)
        _, exact = reference(s, s0, rho, integral)
        expected = exact + beta * (np.tanh(s / width) - np.sign(s))
        np.testing.assert_allclose(derivative.rho, expected, rtol=1e-12, atol=1e-11)
