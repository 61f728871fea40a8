"""Gain tuning: gradients through the rollout, the optimiser loop, bounds, failures, the CLI."""

import csv
import importlib.metadata
import json
import math
import re
import tomllib
from types import SimpleNamespace

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from click.testing import CliRunner

import robust_adp as radp
from robust_adp import MetricSettings, SimulationSettings, learning
from robust_adp._axes import Grid, MonteCarlo, Normal
from robust_adp._leaf_path import leaf_path
from robust_adp.app.cli import main
from robust_adp.app.config import load_config
from robust_adp.app.tune import read_tune_spec
from robust_adp.app.tune._run import _STATUS, _check_line, _sign_width_note
from robust_adp.phases import count
from robust_adp.tune import (
    TERMS,
    MetricObjective,
    TuneError,
    TuneParameter,
    make_optimizer,
    metric_terms,
    minimise,
    tune,
)
from robust_adp.tune._tune import Rollout

from . import _nondegenerate
from .conftest import CONFIGS

FORWARD = dfx.ForwardMode()


# --- Known optima and gradients through whole rollouts ---------------------------------------


def _regulator(x0=1.0):
    """x' = x + u with the actor frozen (ka1 = ka2 = 0; the critic learns but does not act):
    u = -R^-1 b dpsi' Wa = -2 Wa x / R, a linear feedback u = -K x with K = 2 Wa / R."""
    learner = learning.ActorCritic(
        basis=learning.QuadraticBasis(1),
        Q=jnp.eye(1),
        R=jnp.eye(1),
        kc=1.0,
        normaliser=1.0,
        ka1=0.0,
        ka2=0.0,
        actor_factor=1.0,
        cost_weight=0.5,
        critic_weights0=jnp.ones(1),
        actor_weights0=jnp.ones(1),
        covariance0=jnp.eye(1),
    )
    return radp.regulator(lambda x: x, lambda x: jnp.ones((1, 1)), learner, x0=[x0])


def _quadratic_cost(traj):
    """int_0^T (x^2 + u^2) dt, the user's cost (its weights are not the learner's R)."""
    running = traj.tracking_error[:, 0] ** 2 + traj.plant_input[:, 0] ** 2
    return jnp.trapezoid(running, traj.sample_ts)


@pytest.fixture(scope="module")
def regulator_loop():
    return _regulator()


REGULATOR_SIM = SimulationSettings(t1=10.0, rtol=1e-10, atol=1e-10, output_dt=10.0)


@pytest.mark.slow
@pytest.mark.ci
@pytest.mark.parametrize("gradient", ["forward", "reverse"])
def test_tune_recovers_the_lqr_gain_through_an_inverted_matrix_gain(regulator_loop, gradient):
    # a = b = q = r = 1: P = 1 + sqrt(2) solves 2aP - P^2 b^2 / r + q = 0 and K* = b P / r;
    # the cost from x0 = 1 is P (e^{-2 sqrt 2 T} of it is cut off at T = 10). The tuned leaf is
    # the learner's R, which enters as R^-1: K = 2 / R, so R* = 2 / K* = 2 (sqrt 2 - 1), and
    # through the log parameter K = 2 exp(-theta).
    riccati = 1 + math.sqrt(2)
    result = tune(
        regulator_loop,
        [TuneParameter("learner.R.0.0", lower=0.2, upper=1.9, log=True, name="R")],
        _quadratic_cost,
        optax.sgd(0.2),
        sim=REGULATOR_SIM,
        gradient=gradient,
        iterations=40,
        rtol=1e-12,
        gtol=1e-9,
    )
    assert result.status == "converged"
    assert result.history[0].values == {"R": 1.0}
    assert result.best["R"] == pytest.approx(2 / riccati, rel=1e-5)
    assert result.best_loss == pytest.approx(riccati, rel=2e-6)
    assert result.history[0].loss > result.best_loss * 1.02
    assert float(result.loop.learner.R[0, 0]) == result.best["R"]
    assert float(regulator_loop.learner.R[0, 0]) == 1.0


@pytest.mark.slow
@pytest.mark.ci
@pytest.mark.parametrize(("aggregate", "expected"), [("mean", 2.5), ("max", 4.0)])
def test_scenarios_are_variants_of_the_loop_aggregated_by_mean_or_worst_case(
    regulator_loop, aggregate, expected
):
    # x(0)^2 of the scenarios x0 = 1 and x0 = 2 (a scalar into the state vector `initial`).
    result = tune(
        regulator_loop,
        [TuneParameter("learner.R.0.0")],
        lambda traj: traj.tracking_error[0, 0] ** 2,
        sim=SimulationSettings(t1=0.1, output_dt=0.1),
        scenarios=[Grid("initial", (1.0, 2.0))],
        aggregate=aggregate,
        gradient="forward",
        iterations=0,
    )
    assert result.initial_loss == pytest.approx(expected, rel=1e-12)
    assert result.history[0].gradient == {"learner.R.0.0": 0.0}


@pytest.mark.slow
@pytest.mark.ci
def test_a_normalised_metric_objective_starts_at_the_sum_of_its_weights(
    regulator_loop, monkeypatch
):
    """The terms that normalise the objective come from the compiled loss and gradient: one
    trace of the rollout for the normalisation and every iteration (its scale is an array
    argument, not part of the traced function)."""
    from robust_adp.tune import _tune

    traces = []
    original = _tune.simulate

    def counted(*args, **kwargs):
        traces.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(_tune, "simulate", counted)
    seen = []
    result = tune(
        regulator_loop,
        [TuneParameter("learner.R.0.0", log=True)],
        MetricObjective({"rmse": 1.0, "energy": 0.5}, normalise=True),
        optax.sgd(0.1),
        sim=SimulationSettings(t1=0.1, output_dt=0.1),
        scenarios=[Grid("initial", (1.0, 2.0))],
        gradient="forward",
        iterations=2,
        callback=lambda it: seen.append(len(traces)),
    )
    assert len(result.history) == 3 and seen == [1, 1, 1]
    assert result.initial_loss == pytest.approx(1.5, rel=1e-12)
    # A larger R is a smaller gain: more error, less energy.
    assert result.history[0].gradient["learner.R.0.0"] != 0
    # Each iteration keeps its scenarios' unscaled terms, from which the scale came.
    first = result.history[0].aux
    scale = result.loss.objective_with_scale().scale
    assert scale == {k: pytest.approx(float(np.mean(first[k]))) for k in ("rmse", "energy")}
    assert result.history[1].aux["rmse"].shape == (2,)


def test_a_failed_rollout_at_the_start_is_an_error(regulator_loop):
    with pytest.raises(TuneError, match="not finite at the initial values"):
        tune(
            regulator_loop,
            [TuneParameter("learner.R.0.0")],
            _quadratic_cost,
            sim=SimulationSettings(t1=1.0, output_dt=1.0, max_steps=5),
            gradient="forward",
            iterations=3,
        )


def test_a_user_objective_must_return_a_scalar(regulator_loop):
    with pytest.raises(TuneError, match="must return a scalar, got shape"):
        tune(
            regulator_loop,
            [TuneParameter("learner.R.0.0")],
            lambda traj: traj.tracking_error[0],
            sim=SimulationSettings(t1=0.1, output_dt=0.1),
            iterations=0,
        )


TIGHT = ["sim.rtol=1e-12", "sim.atol=1e-12"]
TV_RISE_POINT = [
    "controller.sign_width=0.05",
    "controller.ks0=[900.0, 900.0]",
    "controller.alpha0=[2.7, 400.0]",
    "controller.beta=2.4",
]
# ks0 is one value broadcast into both elements; alpha0 one element each.
TV_RISE_PARAMS = ["controller.ks0", "controller.alpha0.0", "controller.alpha0.1", "controller.beta"]
TV_RISE_OBJECTIVE = MetricObjective({"rmse": 1.0, "energy": 1e-3})


def _independent_loss(loop, sim, objective, adjoint):
    """The objective of the loop with the values set by `eqx.tree_at` (not `LeafPath`),
    with the number of rejected steps."""

    def loss(x):
        ks0, alpha01, alpha02, beta = x
        moved = eqx.tree_at(
            lambda l: (l.controller.ks0, l.controller.alpha0, l.controller.beta),
            loop,
            (jnp.stack([ks0, ks0]), jnp.stack([alpha01, alpha02]), beta),
        )
        options = sim.simulate_options() | {"output_dt": sim.t1}
        traj = radp.simulate(moved, sim.t1, adjoint=adjoint, **options)
        return objective(traj, MetricSettings()), traj.num_rejected_steps

    return jax.jit(loss)


def _central(loss, x0, relative=1e-5):
    out = []
    for i in range(len(x0)):
        h = relative * abs(float(x0[i]))
        step = jnp.zeros_like(x0).at[i].set(h)
        out.append((float(loss(x0 + step)[0]) - float(loss(x0 - step)[0])) / (2 * h))
    return np.array(out)


@pytest.mark.slow
@pytest.mark.ci
def test_tv_rise_gradients_through_an_overflowed_rejected_step_agree():
    """The TV-RISE arm at ks0 = 900, alpha0 = (2.7, 400), beta = 2.4: trial steps overflow
    (|s| ~ 1e43, the critic's lam' is nan) and are rejected. Reverse mode pulled their zero
    cotangent back through the overflowed stages (0 * inf) and through the step times into
    `probing.t_off`, so every gradient was NaN while the loss was finite (as it still is
    without `simulate`'s protection, with `dfx.DirectAdjoint`). Now `tune`'s reverse mode
    agrees with its forward mode, and both with central differences of the smoothed loop."""
    study = load_config(CONFIGS / "arm_tv_rise.toml", TV_RISE_POINT + ["sim.t1=0.01"] + TIGHT)
    params = [TuneParameter(p) for p in TV_RISE_PARAMS]
    gradients = {}
    for gradient in ("forward", "reverse"):
        result = tune(
            study.loop,
            params,
            TV_RISE_OBJECTIVE,
            sim=study.sim,
            gradient=gradient,
            iterations=0,
        )
        gradients[gradient] = np.array([result.history[0].gradient[p] for p in TV_RISE_PARAMS])
    loss = _independent_loss(study.loop, study.sim, TV_RISE_OBJECTIVE, FORWARD)
    x0 = jnp.array([900.0, 2.7, 400.0, 2.4])
    value, rejected = loss(x0)
    assert int(rejected) > 0
    # Not bit for bit: the loop's arrays are arguments of tune's compiled loss and constants
    # of this one, so XLA folds and fuses them differently.
    assert result.initial_loss == pytest.approx(float(value), rel=1e-10)
    unprotected = _independent_loss(study.loop, study.sim, TV_RISE_OBJECTIVE, dfx.DirectAdjoint())
    assert np.all(np.isnan(jax.jit(jax.grad(lambda x: unprotected(x)[0]))(x0)))
    central = _central(loss, x0, relative=1e-3)
    assert np.all(np.abs(central) > 0), "every gain must matter, or the check is empty"
    norm = np.linalg.norm(central)
    # Reverse and forward mode, each differentiating the discrete steps through these
    # overflowing trial steps (measured with tsit5_unrolled in forward mode, which a tuning of
    # several scenarios takes): three components agree to 4e-6 of themselves; alpha0[1]'s
    # (1e-4 of the norm) by 2e-7 of the norm, 1.2e-3 of itself.
    np.testing.assert_allclose(
        gradients["reverse"], gradients["forward"], rtol=3e-5, atol=1e-6 * norm
    )
    # beta moves the loss by 2e-6 of itself in 10 ms, so its difference quotient carries the
    # solver's noise (about 1e-11 of the loss): measured 7e-3 off, 3e-7 of the gradient's norm.
    np.testing.assert_allclose(gradients["forward"], central, rtol=1e-4, atol=1e-6 * norm)


# Covariance resetting with phi1 close to lam(0): several resets in the first 50 ms.
RESETS = ["learner.covariance_policy={kind = 'reset', phi0 = 300.0, phi1 = 0.5}"]
ARM_PARAMS = ["error_system.a1.0.0", "controller.ks", "controller.beta", "controller.alpha.1"]
ARM_OBJECTIVE = MetricObjective({"rmse": 1.0, "energy": 1.0, "critic_weight_error": 0.5})


def _arm_gradients(study, gradient):
    result = tune(
        study.loop,
        [TuneParameter(p) for p in ARM_PARAMS],
        ARM_OBJECTIVE,
        sim=study.sim,
        metrics=study.metrics,
        gradient=gradient,
        iterations=0,
    )
    return result, np.array([result.history[0].gradient[p] for p in ARM_PARAMS])


def _arm_central(study, relative=1e-4):
    paths = [leaf_path(study.loop, p) for p in ARM_PARAMS]
    options = study.sim.simulate_options() | {"output_dt": study.sim.t1}

    @jax.jit
    def loss(x):
        loop = study.loop
        for path, value in zip(paths, x, strict=True):
            loop = path.set(loop, value)
        traj = radp.simulate(loop, study.sim.t1, **options)
        return ARM_OBJECTIVE(traj, study.metrics), traj.num_events

    x0 = jnp.array([np.ravel(p.get(study.loop))[0] for p in paths])
    return _central(loss, x0, relative), int(loss(x0)[1])


@pytest.mark.slow
def test_gradients_through_covariance_resets_agree_with_finite_differences():
    """Reverse mode goes through the checkpointed loop of solves between events; the event
    times move with the gains and are differentiated through the root finder."""
    overrides = ["controller.sign_width=0.05", "sim.t1=0.05", "sim.output_dt=0.05"]
    study = load_config(CONFIGS / "arm_rise.toml", overrides + TIGHT + RESETS)
    assert study.loop.has_events
    central, events = _arm_central(study)
    assert events >= 2
    _, reverse = _arm_gradients(study, "reverse")
    np.testing.assert_allclose(reverse, central, rtol=1e-4)


@pytest.mark.slow
@pytest.mark.ci
def test_unrolled_tsit5_reverse_gradients_equal_diffrax_tsit5s():
    """Reverse mode recomputes every step on the backward pass and redoes accept/reject from
    the recomputation. With its stages inline the unrolled Tsit5 was recompiled there with
    other rounding, flipped borderline steps at these tolerances and gave gradients off by
    1e-4 to 5e-4; with the stages in a checkpointed loop the two solvers' reverse gradients
    agree to rounding (the steps are the same; measured 1e-11). Two reverse-mode compiles
    (2.5 min), so in the CI selection."""
    gradients = []
    for solver in ("tsit5", "tsit5_unrolled"):
        overrides = ["controller.sign_width=0.05", "sim.t1=0.2", f"sim.solver='{solver}'"]
        study = load_config(CONFIGS / "arm_rise.toml", overrides + TIGHT)
        gradients.append(_arm_gradients(study, "reverse")[1])
    np.testing.assert_allclose(gradients[1], gradients[0], rtol=1e-8)


@pytest.mark.slow
@pytest.mark.ci
def test_arm_gradients_agree_with_central_finite_differences():
    """Elements of a matrix (a1) and of a vector (alpha) gain, and the critic's weight error."""
    overrides = ["controller.sign_width=0.05", "sim.t1=0.2", "sim.output_dt=0.2"]
    study = load_config(CONFIGS / "arm_rise.toml", overrides + TIGHT)
    central, _ = _arm_central(study)
    assert np.all(np.abs(central) > 0), "every gain must matter, or the check is empty"
    for gradient in ("reverse", "forward"):
        np.testing.assert_allclose(_arm_gradients(study, gradient)[1], central, rtol=1e-4)


# --- The optimiser loop ------------------------------------------------------------------------


def _outside_the_box(values, adjoint):
    return (values["w"] - 5.0) ** 2 + (jnp.log(values["g"]) - 3.0) ** 2


# The minimum of `_outside_the_box` (w = 5, g = e^3) lies outside this box.
BOX = [
    TuneParameter("w", initial=0.0, lower=-1.0, upper=2.0),
    TuneParameter("g", initial=1.0, lower=0.5, upper=4.0, log=True),
]


def test_bounds_hold_at_every_iteration():
    # The unconstrained minimum (w = 5) lies outside the box; log parameters stay positive.
    result = minimise(_outside_the_box, BOX, optimizer=optax.adam(0.5), iterations=40)
    for it in result.history:
        assert -1.0 <= it.values["w"] <= 2.0
        assert 0.5 <= it.values["g"] <= 4.0
    assert result.best["w"] == pytest.approx(2.0)
    assert result.best["g"] == pytest.approx(4.0)
    # Pinned at the bounds, the free gradient vanishes.
    assert result.history[-1].gradient_norm == pytest.approx(0.0, abs=1e-9)


def _cliff(values, adjoint):
    """(w - 5)^2, but the 'rollout' fails (NaN) for w > 3."""
    w = values["w"]
    return jnp.where(w > 3.0, jnp.nan, (w - 5.0) ** 2)


def test_non_finite_steps_are_rejected_and_halved():
    result = minimise(
        _cliff, [TuneParameter("w", initial=0.0)], optimizer=optax.sgd(0.4), iterations=30
    )
    assert result.rejected > 0
    assert any(it.rejected > 0 and it.step_scale < 1 for it in result.history)
    assert all(math.isfinite(it.loss) and it.values["w"] <= 3.0 for it in result.history)
    assert 2.9 < result.best["w"] <= 3.0


def test_a_run_whose_gradient_turns_non_finite_keeps_the_last_good_values():
    result = minimise(
        _cliff,
        [TuneParameter("w", initial=0.0)],
        optimizer=optax.sgd(0.4),
        iterations=30,
        max_halvings=0,
    )
    assert result.status == "non_finite"
    good = [it for it in result.history if math.isfinite(it.loss)]
    assert good == result.history
    assert result.best["w"] == result.history[-1].values["w"] <= 3.0
    assert result.best_loss == pytest.approx((result.best["w"] - 5.0) ** 2)


def test_non_finite_at_the_start_is_an_error():
    with pytest.raises(TuneError, match="not finite at the initial values"):
        minimise(_cliff, [TuneParameter("w", initial=4.0)], iterations=3)


def test_unknown_optimiser_is_an_error():
    with pytest.raises(TuneError, match="optax has no optimiser 'adamm'"):
        make_optimizer("adamm", {"learning_rate": 0.1})


def _projected_sgd(gradient, z0, lower, upper, lr, steps):
    """The textbook projected gradient recurrence z <- clip(z - lr grad(z)), with the free
    gradient norm (components pushing out of the box at an active bound removed)."""
    z, out = np.asarray(z0, dtype=float), []
    for _ in range(steps + 1):
        g = gradient(z)
        pinned = ((z <= lower) & (g > 0)) | ((z >= upper) & (g < 0))
        out.append((z, float(np.linalg.norm(np.where(pinned, 0.0, g)))))
        z = np.clip(z - lr * g, lower, upper)
    return out


def test_an_overshooting_step_is_projected_and_the_next_step_leaves_the_bound():
    # From w = 0 the first sgd step goes to 2.7, outside the box; projected, it stops at the
    # bound 2, where the gradient points back inside, so the next iterate is inside again. An
    # iterate kept at 2.7 and only clipped when evaluated follows another path.
    lr, lower, upper = 0.9, -1.0, 2.0
    result = minimise(
        lambda values, adjoint: (values["w"] - 1.5) ** 2,
        [TuneParameter("w", initial=0.0, lower=lower, upper=upper)],
        optimizer=optax.sgd(lr),
        iterations=8,
    )
    expected = _projected_sgd(lambda z: 2 * (z - 1.5), 0.0, lower, upper, lr, 8)
    assert 0.0 - lr * 2 * (0.0 - 1.5) > upper
    assert len(result.history) == len(expected)
    for it, (z, norm) in zip(result.history, expected, strict=True):
        assert lower <= it.values["w"] <= upper
        assert it.values["w"] == pytest.approx(float(z), rel=1e-12, abs=1e-12)
        assert it.loss == pytest.approx((float(z) - 1.5) ** 2, rel=1e-12, abs=1e-14)
        assert it.gradient_norm == pytest.approx(norm, rel=1e-12, abs=1e-12)
    assert result.history[1].values["w"] == upper
    assert result.history[2].values["w"] < upper


def test_the_optimiser_only_sees_projected_coordinates():
    # adam's momentum keeps pushing both parameters out of the box; the coordinates it is
    # handed (w, and log g for the log parameter) must be the projected ones reported.
    seen = []
    inner = optax.adam(0.5)

    def update(updates, state, params=None):
        seen.append(np.asarray(params))
        return inner.update(updates, state, params)

    result = minimise(
        _outside_the_box,
        BOX,
        optimizer=optax.GradientTransformation(inner.init, update),
        iterations=20,
        gtol=-1.0,  # neither stopping rule: the run goes on, pinned on the bounds
        patience=21,
    )
    assert len(seen) == len(result.history) - 1 == 20
    for z, it in zip(seen, result.history, strict=False):
        assert -1.0 <= z[0] <= 2.0
        assert math.log(0.5) <= z[1] <= math.log(4.0)
        np.testing.assert_allclose(z, [it.values["w"], math.log(it.values["g"])], rtol=1e-14)
    assert seen[-1][0] == 2.0


def test_the_gradient_at_a_bound_is_the_loss_gradient():
    # Started on the upper bounds, with the loss decreasing inwards: d/dw (w - 1.5)^2 = 1 at
    # w = 2, and d/dz (e^z - 9)^2 = 2 g (g - 9) = 20 at g = e^z = 10 (exp(log 10) rounds
    # above 10). Neither is pinned, so both count in the free norm, and one sgd step moves
    # each inwards by lr times its own derivative.
    parameters = [
        TuneParameter("w", initial=2.0, lower=-1.0, upper=2.0),
        TuneParameter("g", initial=10.0, lower=1.0, upper=10.0, log=True),
    ]

    def loss(values, adjoint):
        return (values["w"] - 1.5) ** 2 + (values["g"] - 9.0) ** 2

    assert float(jnp.exp(jnp.log(10.0))) > 10.0
    result = minimise(loss, parameters, optimizer=optax.sgd(0.01), iterations=1)
    assert result.history[0].gradient == pytest.approx({"w": 1.0, "g": 20.0}, rel=1e-12)
    assert result.history[0].gradient_norm == pytest.approx(math.hypot(1.0, 20.0), rel=1e-12)
    assert result.history[1].values["w"] == pytest.approx(2.0 - 0.01, rel=1e-12)
    assert result.history[1].values["g"] == pytest.approx(10.0 * math.exp(-0.2), rel=1e-12)


def test_a_log_parameter_takes_relative_steps():
    # adam's first step is -lr sign(gradient) in the optimiser's coordinate; for a log
    # parameter that multiplies the value by exp(-lr) or exp(lr), at any scale.
    def loss(values, adjoint):
        return (values["big"] / 10.0 - 1.0) ** 2 + (values["small"] * 1e3 - 5.0) ** 2

    result = minimise(
        loss,
        [
            TuneParameter("big", initial=1e3, log=True),
            TuneParameter("small", initial=1e-3, log=True),
        ],
        optimizer=optax.adam(0.05),
        iterations=1,
    )
    assert result.history[1].values["big"] == pytest.approx(1e3 * math.exp(-0.05), rel=1e-8)
    assert result.history[1].values["small"] == pytest.approx(1e-3 * math.exp(0.05), rel=1e-8)


def test_best_is_the_lowest_loss_in_the_history():
    # adam with a fixed step oscillates about the minimum, so the last iterate is not the best.
    def loss(values, adjoint):
        return (values["w"] - 1.0) ** 2

    result = minimise(
        loss, [TuneParameter("w", initial=-2.0)], optimizer=optax.adam(0.3), iterations=30
    )
    losses = [it.loss for it in result.history]
    k = int(np.argmin(losses))
    assert 0 < k < len(losses) - 1
    assert losses[-1] > losses[k]
    assert result.best == result.history[k].values
    assert result.best_loss == losses[k]
    assert result.best_loss == pytest.approx((result.best["w"] - 1.0) ** 2, rel=1e-12)


def test_patience_does_not_report_convergence_held_on_a_bound_worse_than_the_best():
    # adam passes close to w = 1 and its momentum then holds the iterate on the bound 1.5
    # (loss 0.25) for several iterations: the loss change there is exactly 0.
    result = minimise(
        lambda values, adjoint: (values["w"] - 1.0) ** 2,
        [TuneParameter("w", initial=-2.0, upper=1.5)],
        optimizer=optax.adam(0.3),
        iterations=30,
        rtol=0.0,
        patience=3,
    )
    at_bound = [k for k, it in enumerate(result.history) if it.values["w"] == 1.5]
    assert len(at_bound) > 3
    assert at_bound == list(range(at_bound[0], at_bound[0] + len(at_bound)))
    assert min(it.loss for it in result.history[: at_bound[0]]) < 0.25 / 100
    assert result.status == "iterations"
    assert len(result.history) == 31
    assert result.history[at_bound[-1] + 1].values["w"] < 1.5


def _minimise_along(path, **settings):
    """`minimise` of the loss 1 + w from w = 0.5 with an optimiser that moves w along `path`."""
    points = iter(path)
    scripted = optax.GradientTransformation(
        lambda params: optax.EmptyState(),
        lambda updates, state, params: (next(points) - params, state),
    )
    return minimise(
        lambda values, adjoint: 1.0 + values["w"],
        [TuneParameter("w", initial=0.5)],
        optimizer=scripted,
        **settings,
    )


def test_patience_counts_only_iterations_within_rtol_of_the_best():
    # A scripted optimiser moves w along the path below; the loss 1 + w goes 1.5, 1 (the
    # best), 1.15 three times (quiet, but more than rtol = 0.1 above the best), then 1.08
    # (within rtol of the best): the three quiet iterations near the best end at iteration 7.
    path = [0.0, 0.15, 0.15, 0.15, 0.08, 0.08, 0.08, 0.08, 0.08, 0.08]
    result = _minimise_along(path, iterations=9, rtol=0.1, patience=3)
    assert [round(it.loss, 12) for it in result.history[:6]] == [1.5, 1.0, 1.15, 1.15, 1.15, 1.08]
    assert result.status == "converged"
    assert len(result.history) == 8
    assert result.best_loss == 1.0


def test_a_zero_free_gradient_on_a_bound_worse_than_the_best_is_not_convergence():
    # w^2 exp(-w^2): the start 0.2 has loss 0.038; one long sgd step crosses the hump to the
    # bound -2 (loss 4 e^-4 = 0.073), where the loss decreases outwards: pinned, free gradient
    # norm 0, and sgd stays there.
    result = minimise(
        lambda values, adjoint: values["w"] ** 2 * jnp.exp(-(values["w"] ** 2)),
        [TuneParameter("w", initial=0.2, lower=-2.0)],
        optimizer=optax.sgd(10.0),
        iterations=5,
    )
    assert all(it.values["w"] == -2.0 and it.gradient_norm == 0.0 for it in result.history[1:])
    assert result.history[1].loss == pytest.approx(4 * math.exp(-4), rel=1e-12)
    assert result.status == "iterations"
    assert result.best == {"w": 0.2}
    assert result.best_loss == pytest.approx(0.04 * math.exp(-0.04), rel=1e-12)


def test_a_run_at_its_best_point_converges_by_patience_and_by_gtol():
    # sgd with lr 0.5 on (w - 1)^2 reaches w = 1 exactly in one step, and stays there.
    def run(gtol):
        return minimise(
            lambda values, adjoint: (values["w"] - 1.0) ** 2,
            [TuneParameter("w", initial=0.0)],
            optimizer=optax.sgd(0.5),
            iterations=20,
            rtol=0.0,
            gtol=gtol,
            patience=3,
        )

    by_gtol = run(gtol=0.0)
    assert by_gtol.status == "converged"
    assert len(by_gtol.history) == 2
    by_patience = run(gtol=-1.0)  # a negative gtol turns the gradient rule off
    assert by_patience.status == "converged"
    assert len(by_patience.history) == 5
    assert by_patience.best == {"w": 1.0}


def test_non_finite_steps_are_halved_until_finite():
    # sgd on _cliff: each trial w + s u with u = -0.4 * 2 (w - 5) is rejected while w + s u > 3,
    # s halving from 1 for each iteration; after more than 8 halvings the run stops.
    result = minimise(
        _cliff, [TuneParameter("w", initial=0.0)], optimizer=optax.sgd(0.4), iterations=20
    )
    w, expected, total = 0.0, [], 0
    while True:
        step, scale, rejected = -0.4 * 2 * (w - 5.0), 1.0, 0
        while w + scale * step > 3.0 and rejected <= 8:
            scale, rejected = scale / 2, rejected + 1
        total += rejected
        if rejected > 8:
            break
        w += scale * step
        expected.append((w, scale, rejected))
    assert 3 <= len(expected) < 20
    assert result.status == "non_finite"
    assert result.rejected == total
    assert len(result.history) == len(expected) + 1
    for it, (w, scale, rejected) in zip(result.history[1:], expected, strict=True):
        assert (it.step_scale, it.rejected) == (scale, rejected)
        assert it.values["w"] == pytest.approx(w, rel=1e-12)


def test_patience_counts_consecutive_quiet_iterations_only():
    # Losses 1.5, 1, 0.999, 0.5, 0.4995, 0.1, 0.0999: every other change is quiet
    # (relative change 1e-3 <= rtol), never two in a row, so patience 2 is never reached.
    path = [0.0, -0.001, -0.5, -0.5005, -0.9, -0.9001]
    result = _minimise_along(path, iterations=6, rtol=0.01, patience=2)
    assert [round(it.loss, 12) for it in result.history] == [
        1.5,
        1.0,
        0.999,
        0.5,
        0.4995,
        0.1,
        0.0999,
    ]
    assert result.status == "iterations"


def test_a_parameter_named_twice_is_an_error():
    with pytest.raises(TuneError, match="'w' appears twice"):
        minimise(_cliff, [TuneParameter("w", initial=0.0), TuneParameter("w", initial=1.0)])


# --- Objective terms -------------------------------------------------------------------------


def _terms_trajectory(finite=True, ok=True):
    rng = np.random.default_rng(5)
    weights = rng.normal(size=(2, 8))
    critic = weights[0] if finite else np.full(8, np.nan)
    return SimpleNamespace(
        tracking_error=jnp.asarray(rng.normal(size=(11, 2))),
        plant_input=jnp.asarray(rng.normal(size=(11, 2))),
        estimation_error=jnp.asarray(rng.normal(size=(11, 3))),
        final_state=SimpleNamespace(
            learner=learning.ActorCriticState(
                critic_weights=jnp.asarray(critic),
                actor_weights=jnp.asarray(weights[1]),
                covariance=jnp.eye(8),
            ),
            observer=SimpleNamespace(),
        ),
        ok=jnp.asarray(ok),
        final_finite=jnp.asarray(finite),
        num_steps=jnp.asarray(7),
    )


def test_objective_terms_are_the_metrics_of_the_trajectory():
    traj = _terms_trajectory()
    ideal = np.linspace(-1.0, 1.0, 8)
    settings = MetricSettings(error_components=(1,), ideal_weights=ideal)
    terms = metric_terms(traj, list(TERMS), settings)
    error = np.asarray(traj.tracking_error)[:, [1]]
    learner = traj.final_state.learner
    expected = {
        "rmse": np.sqrt(np.mean(error**2)),
        "energy": np.abs(np.asarray(traj.plant_input)).sum(),
        "critic_weight_error": np.linalg.norm(np.asarray(learner.critic_weights) - ideal),
        "actor_weight_error": np.linalg.norm(np.asarray(learner.actor_weights) - ideal),
        "terminal_error": abs(error[-1, 0]),
        "observer_error": np.sqrt(np.mean(np.sum(np.asarray(traj.estimation_error) ** 2, 1))),
    }
    assert set(terms) == set(expected)
    for key, value in expected.items():
        assert float(terms[key]) == pytest.approx(value, rel=1e-13), key
    weighted = MetricObjective({"rmse": 2.0, "energy": 0.5}, scale={"rmse": 4.0, "energy": 1.0})
    total = 2.0 * expected["rmse"] / 4.0 + 0.5 * expected["energy"]
    assert float(weighted(traj, settings)) == pytest.approx(total, rel=1e-13)


def test_the_loss_divides_each_term_by_its_own_scale():
    """`RolloutLoss` weighs and scales the terms in the objective's order, whatever order the
    terms come in (a dict's leaves are sorted: energy before rmse), and `rescaled` takes each
    scale from its own term."""
    from robust_adp.tune._tune import RolloutLoss

    traj = _terms_trajectory()
    settings = MetricSettings()
    terms = metric_terms(traj, ["rmse", "energy"], settings)
    objective = MetricObjective({"rmse": 2.0, "energy": 0.5}, normalise=True)
    loss = RolloutLoss(None, objective, settings, "mean")
    aux = {k: np.array([float(v), 3.0 * float(v)]) for k, v in terms.items()}
    scaled = loss.rescaled({**aux, "num_steps": np.array([1, 1])})
    value, out = scaled._scenario(traj)
    rmse, energy = float(terms["rmse"]), float(terms["energy"])
    assert rmse != energy
    # Each scale is the mean over the two scenarios of its own term: 2 x the one-trajectory one.
    expected = 2.0 * rmse / (2.0 * rmse) + 0.5 * energy / (2.0 * energy)
    assert float(value) == pytest.approx(expected, rel=1e-13)
    assert scaled.objective_with_scale().scale == {
        "rmse": pytest.approx(2.0 * rmse),
        "energy": pytest.approx(2.0 * energy),
    }


@jax.custom_jvp
def _squared_with_a_wrong_derivative(x):
    return x**2


@_squared_with_a_wrong_derivative.defjvp
def _wrong_derivative(primals, tangents):
    (x,), (dx,) = primals, tangents
    return x**2, 3.0 * x * dx  # 2x is right


def _check_loss(values, adjoint):
    return _squared_with_a_wrong_derivative(values["a"] - 1.0) + (values["b"] - 2.0) ** 2


def test_the_gradient_check_finds_a_wrong_derivative_and_which_parameter_has_it():
    parameters = [TuneParameter("a", initial=3.0), TuneParameter("b", initial=0.5, log=True)]
    result = minimise(_check_loss, parameters, iterations=0, check_tolerance=1e-2)
    check = result.history[0].check
    assert not check.agrees and check.disagreeing() == ["a"]
    # d/da by the (wrong) derivative 3 (a - 1) = 6, by central differences 2 (a - 1) = 4
    # (exact for a quadratic); b is right: d/d log b = 2 (b - 2) b = -1.5.
    assert check.by_parameter["a"] == pytest.approx((6.0, 4.0), rel=1e-9)
    assert check.by_parameter["b"] == pytest.approx((-1.5, -1.5), rel=1e-6)

    def right(values, adjoint):
        return (values["a"] - 1.0) ** 2 + (values["b"] - 2.0) ** 2

    check = minimise(right, parameters, iterations=0, check_tolerance=1e-2).history[0].check
    assert check.agrees and check.by_parameter == {} and check.disagreement < 1e-6
    # A parameter on its bound is left out; with every one there, nothing is compared.
    pinned = [TuneParameter("a", initial=3.0, upper=3.0), TuneParameter("b", 2.0, upper=2.0)]
    check = minimise(right, pinned, iterations=0, check_tolerance=1e-2).history[0].check
    assert check.skipped and not check.agrees
    assert minimise(right, parameters, iterations=0).history[0].check is None


@jax.custom_jvp
def _squared_with_a_derivative_5_percent_large(x):
    return x**2


@_squared_with_a_derivative_5_percent_large.defjvp
def _large_derivative(primals, tangents):
    (x,), (dx,) = primals, tangents
    return x**2, 2.1 * x * dx  # 2x is right


def _sum_of_squares_5_percent_off(values, adjoint):
    return sum(_squared_with_a_derivative_5_percent_large(values[n]) for n in "abc")


def test_the_gradient_check_is_relative_to_the_derivative_along_its_direction():
    """Every derivative 5 % large, at a point whose gradient is almost orthogonal to the
    check's direction d: the difference is 5 % of the derivative along d, though only 0.5 % of
    the gradient's norm; the check reports it against the larger of the two derivatives along
    d and a tenth of the norm (central differences are exact for a quadratic)."""

    def check_at(x):
        parameters = [TuneParameter(n, initial=float(v)) for n, v in zip("abc", x, strict=True)]
        result = minimise(_sum_of_squares_5_percent_off, parameters, iterations=0,
                          check_tolerance=1e-2)  # fmt: skip
        return result.history[0].check

    d = np.array([check_at([0.5, 0.5, 0.5]).direction[n] for n in "abc"])  # from the names
    e = np.eye(3)[int(np.argmin(np.abs(d)))]
    x = 0.5 * (e - (e @ d) * d) / np.linalg.norm(e - (e @ d) * d) + 0.05 * d  # |x| < 1
    check = check_at(x)
    assert check.along_direction == pytest.approx(2.1 * 0.05, rel=1e-9)
    assert check.central_difference == pytest.approx(2.0 * 0.05, rel=1e-6)
    norm = 2.1 * np.linalg.norm(x)
    expected = 0.1 * 0.05 / max(2.1 * 0.05, 0.1 * norm)
    assert expected > 0.04 and check.disagreement == pytest.approx(expected, rel=1e-5)
    assert not check.agrees


def test_plugin_files_are_written_relative_to_the_directory_of_the_toml(tmp_path):
    from robust_adp.app.tune._run import _relative_plugins

    raw = {"plugins": [str(tmp_path / "user" / "p.py"), "mypkg.systems"], "sim": {"t1": 1.0}}
    relative = _relative_plugins(raw, tmp_path / "runs" / "tune")
    assert relative["plugins"] == ["../../user/p.py", "mypkg.systems"]
    assert relative["sim"] == raw["sim"] and raw["plugins"][0].startswith("/")


@pytest.mark.parametrize("finite, ok", [(False, True), (True, False)])
def test_a_failed_or_non_finite_rollout_makes_every_term_nan(finite, ok):
    traj = _terms_trajectory(finite=finite, ok=ok)
    terms = metric_terms(traj, ["rmse", "energy"], MetricSettings())
    assert np.isnan(float(terms["rmse"])) and np.isnan(float(terms["energy"]))


@pytest.mark.parametrize(
    ("weights", "message"),
    [
        ({"rmse": 1.0, "bogus": 1.0}, "objective.bogus: unknown term"),
        ({"rmse": -1.0}, "finite and non-negative"),
        ({"rmse": 0.0}, "give a positive weight"),
    ],
)
def test_bad_metric_objectives_are_errors(weights, message):
    with pytest.raises(TuneError, match=message):
        MetricObjective(weights)


def test_weight_error_terms_need_ideal_weights():
    with pytest.raises(TuneError, match="needs metrics.ideal_weights"):
        metric_terms(_terms_trajectory(), ["critic_weight_error"], MetricSettings())


# --- Specs and the CLI -----------------------------------------------------------------------

SMOOTH_ARM = """
name = "spec_check"
base = "{base}"
set = ["sim.t1=0.3"]
sign_width = 0.05
[objective]
rmse = 1.0
energy = 1.0
critic_weight_error = 0.5
[[param]]
path = "error_system.a1.0.0"
name = "a1_11"
[[param]]
path = "controller.ks"
name = "ks"
[scenarios]
[[scenarios.axis]]
path = "initial.q.0"
values = [0.3, 0.5]
"""


def _spec(tmp_path, text, name="spec.toml", base="arm_rise.toml"):
    path = tmp_path / name
    path.write_text(text.replace("{base}", (CONFIGS / base).as_posix()))
    return path


def _rollout_from_text(tmp_path, text, base="arm_rise.toml"):
    spec, study = read_tune_spec(_spec(tmp_path, text, base=base))
    return Rollout(study.loop, spec.parameters(), study.sim, spec.scenario_axes(), spec.gradient)


def test_a_spec_builds_the_loop_its_parameters_and_scenarios(tmp_path):
    rollout = _rollout_from_text(tmp_path, SMOOTH_ARM)
    assert rollout.initial == {"a1_11": 15.6, "ks": 210.0}
    assert rollout.scenarios == 2
    assert float(rollout.loop.controller.sign_width) == 0.05


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (("rmse = 1.0", "rmse = 1.0\nbogus = 2.0"), "objective.bogus: unknown key"),
        (('path = "controller.ks"', 'path = "controller.kss"'), "RISE has no field 'kss'"),
        (('path = "controller.ks"', 'path = "sim.t1"'), "ClosedLoop has no field 'sim'"),
        (('path = "controller.ks"', 'path = "error_system.a1"'), "error_system.a1.0.0"),
        (('path = "controller.ks"', 'path = "initial.q"\ninitial = 0.4'), "overlaps 'initial.q.0'"),
        (("energy = 1.0", "energy = -1.0"), "objective.energy"),
        (("sign_width = 0.05", "sign_width = -1.0"), "sign_width"),
        (("[[scenarios.axis]]", "[[scenarios.axis]]\nlinspace = [0, 1, 3]"), "exactly one"),
    ],
)
def test_bad_specs_get_one_line_errors(tmp_path, edit, message):
    text = SMOOTH_ARM.replace(*edit)
    with pytest.raises(TuneError, match=message) as error:
        _rollout_from_text(tmp_path, text)
    assert "\n" not in str(error.value)


def test_sign_width_needs_a_controller_with_a_sign_term(tmp_path):
    text = SMOOTH_ARM.replace('path = "controller.ks"', 'path = "error_system.b_eta"')
    with pytest.raises(TuneError, match="sign_width: needs a controller with a sign term"):
        _rollout_from_text(tmp_path, text, base="vessel_ndo.toml")


@pytest.mark.parametrize("name", ["arm_rise_gains", "arm_tv_rise_robust", "vessel_ndo_gains"])
def test_the_shipped_specs_build(name):
    spec, study = read_tune_spec(CONFIGS / "tuning" / f"{name}.toml")
    rollout = Rollout(study.loop, spec.parameters(), study.sim, spec.scenario_axes())
    assert len(rollout.initial) == len(spec.param)
    assert rollout.scenarios == (8 if spec.scenarios else 1)


CLI_SPEC = """
name = "cli"
base = "{base}"
set = ["sim.t1=0.2", "sim.solver='dopri5'"]  # compiles in half the time of unrolled tsit5
sign_width = 0.05
gradient = "forward"
iterations = 3
[optimizer]
name = "adam"
learning_rate = 0.05
[objective]
rmse = 1.0
energy = 0.5
[[param]]
path = "controller.ks"
log = true
lower = 1.0
[[param]]
path = "controller.beta"
log = true
lower = 0.1
upper = 10.0
[[param]]
path = "error_system.a1.1.1"
name = "a1_22"
log = true
[scenarios]
[[scenarios.axis]]
path = "initial.q.0"
values = [0.3, 0.5]
"""


@pytest.mark.slow
@pytest.mark.ci
def test_cli_tune_writes_the_run_directory(tmp_path):
    out = tmp_path / "run"
    result = CliRunner().invoke(
        main, ["tune", str(_spec(tmp_path, CLI_SPEC)), "--out", str(out)], catch_exceptions=False
    )
    assert result.exit_code == 0, result.output
    assert "sgn smoothed to tanh(x / 0.05)" in result.output
    with (out / "history.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["iteration"]) for r in rows] == list(range(len(rows)))
    assert {"loss", "controller.ks", "controller.beta", "a1_22", "gradient_norm"} <= set(rows[0])
    report = json.loads((out / "result.json").read_text())
    assert report["provenance"]["versions"]["optax"] == importlib.metadata.version("optax")
    assert report["scenarios"] == 2
    assert report["sign_width"] == 0.05
    assert report["initial_loss"] == pytest.approx(1.5)
    assert report["best_loss"] <= report["initial_loss"]
    assert set(report["before"]) == {"rmse", "energy"}
    tuned = load_config(out / "tuned.toml").loop
    assert float(tuned.controller.sign_width) == 0.05
    assert float(tuned.controller.beta) == pytest.approx(report["tuned"]["controller.beta"])
    np.testing.assert_allclose(tuned.controller.ks, report["tuned"]["controller.ks"])
    # One element of the matrix gain is tuned; the others are the base's.
    base = load_config(CONFIGS / "arm_rise.toml").loop.error_system.a1
    expected = np.asarray(base).copy()
    expected[1, 1] = report["tuned"]["a1_22"]
    np.testing.assert_allclose(tuned.error_system.a1, expected, rtol=1e-15)
    for name in ("loss.png", "parameters.png", "best.toml", "initial.toml"):
        assert (out / name).exists()
    # The last line and tuned.toml's header count the iterations in words, once.
    (line,) = [x for x in result.stdout.splitlines() if x.startswith(tuple(_STATUS.values()))]
    count = len(rows) - 1
    assert f" in {count} iterations, best at iteration {report['best_iteration']};" in line
    header = (out / "tuned.toml").read_text().splitlines()[0]
    assert header.endswith(f" of {count} iterations ({_STATUS[report['status']]})"), header


def test_a_count_of_one_is_singular():
    assert [count(n, "iteration") for n in (0, 1, 2)] == [
        "0 iterations",
        "1 iteration",
        "2 iterations",
    ]


def test_a_spec_sign_width_of_zero_is_the_exact_sgn_in_the_words_and_the_hint():
    """A spec's `sign_width = 0` is the exact sgn: the header and tuned.toml say so (not
    "smoothed to width 0"), and a disagreeing gradient check suggests smoothing it, as it
    does for an exact sgn in the config; a spec's positive width is smoothing, whatever the
    config's."""
    assert _sign_width_note(None, "smoothed {:g}", "exact") == ""
    assert _sign_width_note(0.0, "smoothed {:g}", "exact") == "exact"
    assert _sign_width_note(0.05, "smoothed {:g}", "exact") == "smoothed 0.05"
    check = SimpleNamespace(
        agrees=False,
        skipped=None,
        disagreement=0.8,
        tolerance=0.01,
        disagreeing=lambda: ["controller.beta"],
    )
    exact_config = load_config(CONFIGS / "arm_rise.toml")  # sign_width = 0.0
    smooth_config = load_config(CONFIGS / "arm_rise.toml", ["controller.sign_width=0.05"])
    hint = "sign_width = 0.05 in the spec"
    assert hint in _check_line(check, smooth_config, "reverse", 0.0)
    assert hint in _check_line(check, exact_config, "reverse", None)
    assert hint not in _check_line(check, exact_config, "reverse", 0.05)
    assert hint not in _check_line(check, smooth_config, "reverse", None)


def test_cli_tune_bad_spec_exits_2_and_writes_nothing(tmp_path):
    text = CLI_SPEC.replace("iterations = 3", "iterations = -1")
    out = tmp_path / "x"
    result = CliRunner().invoke(main, ["tune", str(_spec(tmp_path, text)), "--out", str(out)])
    assert result.exit_code == 2
    assert result.output.strip().startswith("error: iterations")
    assert not out.exists()


# The smallest run the command allows: no iteration, no cost measurement, two Monte Carlo
# scenarios drawn with seed 7.
SEEDED_SPEC = """
name = "seeded"
base = "{base}"
set = ["sim.t1=0.05", "sim.solver='dopri5'"]
gradient = "forward"
iterations = 0
measure_cost = false
[objective]
rmse = 1.0
[[param]]
path = "controller.kp.0"
log = true
[scenarios.monte_carlo]
samples = 2
seed = 7
[[scenarios.monte_carlo.param]]
path = "initial.q.0"
uniform = [0.3, 0.5]
"""


def test_a_tuning_run_records_the_provenance_and_its_seeds_in_every_file(tmp_path):
    from PIL import Image

    from robust_adp.app.tune._run import run_tune

    out = tmp_path / "run"
    run_tune(_spec(tmp_path, SEEDED_SPEC, base="arm_pd.toml"), out, echo=lambda message: None)
    report = json.loads((out / "result.json").read_text())
    record = report["provenance"]
    assert record["seeds"] == {"scenarios.monte_carlo.seed": 7}
    assert record["versions"]["optax"] == importlib.metadata.version("optax")
    assert report["scenarios"] == 2
    for name in ("initial.toml", "best.toml", "tuned.toml"):
        lines = (out / name).read_text().splitlines()
        comment = next(line for line in lines if line.startswith("# provenance: "))
        assert json.loads(comment.removeprefix("# provenance: ")) == record, name
    for name in ("loss.png", "parameters.png"):
        with Image.open(out / name) as image:
            assert json.loads(image.text["provenance"]) == record, name
    # The tuned config still loads: the provenance is a comment.
    assert float(load_config(out / "tuned.toml").sim.t1) == 0.05


def test_a_tuning_run_measures_its_gradient_against_a_forward_rollout(tmp_path):
    from robust_adp.app.tune._run import run_tune

    text = SEEDED_SPEC.replace("iterations = 0", "iterations = 2").replace(
        "measure_cost = false", "measure_cost = true"
    )
    out = tmp_path / "run"
    run_tune(_spec(tmp_path, text, base="arm_pd.toml"), out, echo=lambda message: None)
    report = json.loads((out / "result.json").read_text())
    assert report["forward_seconds"] > 0 and report["gradient_seconds"] > 0
    assert report["gradient_cost_in_forward_rollouts"] == pytest.approx(
        report["gradient_seconds"] / report["forward_seconds"]
    )
    for key in ("forward_temp_bytes", "gradient_temp_bytes"):
        assert report[key] is None or (isinstance(report[key], int) and report[key] >= 0), key
    # The gradient's time is the median iteration of the history written beside it.
    with (out / "history.csv").open() as f:
        rows = list(csv.DictReader(f))
    seconds = [float(row["seconds"]) for row in rows]
    assert len(seconds) == 3
    # Normalised by its mean over the two scenarios and averaged over them (the default
    # aggregate), the rmse term starts at its weight.
    assert float(rows[0]["loss"]) == pytest.approx(1.0, rel=1e-9)
    assert report["gradient_seconds"] == pytest.approx(np.median(seconds), abs=1e-4)


def test_a_spec_states_the_seeds_of_its_draws(tmp_path):
    text = SEEDED_SPEC.replace("seed = 7\n", "")
    spec, _ = read_tune_spec(_spec(tmp_path, text, base="arm_pd.toml"))
    assert spec.seeds() == {"scenarios.monte_carlo.seed": 0}  # the documented default
    text = SMOOTH_ARM + '[optimizer]\nname = "noisy_sgd"\nkey = 3\n'
    spec, _ = read_tune_spec(_spec(tmp_path, text))
    assert spec.seeds() == {"optimizer.key": 3}  # a grid draws nothing


# --- What a tuning run of a plugin config writes and says -------------------------------------

PENDULUM_SPEC = """
name = "pendulum"
base = "user/pendulum.toml"
set = ["sim.t1=1.0"]
gradient = "forward"
iterations = {iterations}
[optimizer]
name = "adam"
learning_rate = 0.05
[objective]
rmse = 1.0
energy = 1.0
normalise = true
[[param]]
path = "controller.beta"
log = true
lower = 0.1
upper = 50.0
"""


@pytest.fixture
def pendulum_dir(tmp_path):
    """The pendulum plugin and its config in `tmp_path/user` (`tests._pendulum`); the plugin
    module is forgotten afterwards, as a new process would."""
    import sys

    from robust_adp.app.config._plugins import PLUGIN_PREFIX

    from . import _pendulum

    _pendulum.write(tmp_path / "user")
    yield tmp_path
    sys.modules.pop(PLUGIN_PREFIX + "pendulum", None)


def _pendulum_tune(directory, out, *, iterations=1, sets=()):
    spec = directory / "spec.toml"
    spec.write_text(PENDULUM_SPEC.format(iterations=iterations))
    args = ["tune", str(spec), "--out", str(out)] + [a for s in sets for a in ("--set", s)]
    return CliRunner().invoke(main, args, env={"ROBUST_ADP_CACHE": ""})


@pytest.mark.slow
@pytest.mark.ci
def test_the_gradient_check_names_a_disagreement_and_is_silent_on_agreement(pendulum_dir):
    """An exact `sgn` (sign_width = 0) switches at times that move with `beta`, which the
    derivative through the solve does not see: it differs from central differences, and the
    run says so in one line with what to try. Smoothed, they agree and nothing is said."""
    exact = pendulum_dir / "exact"
    # A faster reference than the config's: more switches of sgn(s) in 2 s.
    sets = ["controller.beta=5.0", "sim.t1=2.0", "reference.parameters.frequency=[6.0]"]
    result = _pendulum_tune(
        pendulum_dir, exact, iterations=0, sets=["controller.sign_width=0.0", *sets]
    )
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    (line,) = [x for x in lines if x.startswith("gradient check")]
    assert lines.index(line) == 1  # before the first iteration's line
    # The phases on stderr, in order: one compiled function, then the iterations.
    phases = [re.match(r"^\[ *\d+\.\d s\] (\w+)", x).group(1) for x in result.stderr.splitlines()]
    assert phases == ["tracing", "compiling", "tuning", "writing"], result.stderr
    assert "differs from central differences" in line and "(in controller.beta)" in line
    assert "sign_width = 0.05 in the spec" in line and "fixed steps" in line
    report = json.loads((exact / "result.json").read_text())["gradient_check"]
    assert not report["agrees"] and report["disagreement"] > report["tolerance"] == 1e-2
    assert report["disagreeing"] == ["controller.beta"]

    smooth = pendulum_dir / "smooth"
    result = _pendulum_tune(pendulum_dir, smooth, iterations=0, sets=sets)
    assert result.exit_code == 0, result.output
    assert "gradient check" not in result.output
    report = json.loads((smooth / "result.json").read_text())["gradient_check"]
    assert report["agrees"] and report["by_parameter"] == {}


@pytest.mark.slow
@pytest.mark.ci
def test_a_tuned_config_names_its_plugin_relative_to_itself_and_runs_where_moved(pendulum_dir):
    import shutil
    import sys

    from robust_adp.app.config._plugins import PLUGIN_PREFIX

    out = pendulum_dir / "runs" / "tuned"
    result = _pendulum_tune(pendulum_dir, out, iterations=1)
    assert result.exit_code == 0, result.output
    for name in ("tuned.toml", "best.toml", "initial.toml"):
        plugins = tomllib.loads((out / name).read_text())["plugins"]
        assert plugins == ["../../user/pendulum.py"], name
    # The run directory and the plugin moved together, elsewhere: the tuned config runs.
    moved = pendulum_dir / "elsewhere"
    shutil.copytree(pendulum_dir / "user", moved / "user")
    shutil.copytree(out, moved / "runs" / "tuned")
    shutil.rmtree(pendulum_dir / "user")
    # As a new process would: the plugin imported from its old place is forgotten.
    sys.modules.pop(PLUGIN_PREFIX + "pendulum", None)
    tuned = moved / "runs" / "tuned" / "tuned.toml"
    args = ["run", str(tuned), "--set", "sim.t1=0.05", "--no-figures", "--quiet"]
    result = CliRunner().invoke(
        main, [*args, "--out", str(moved / "run")], env={"ROBUST_ADP_CACHE": ""}
    )
    assert result.exit_code == 0, result.output
    report = json.loads((out / "result.json").read_text())
    assert float(load_config(tuned).loop.controller.beta) == report["tuned"]["controller.beta"]


def test_best_toml_is_never_behind_the_history_after_a_kill(tmp_path, monkeypatch):
    """A kill between writing best.toml and appending the history line of an improving
    iteration (injected as Ctrl-C at the second of the two writes): best.toml holds a loss no
    worse than every line history.csv keeps."""
    from robust_adp.app import _atomic
    from robust_adp.app.tune import _run

    writes = []
    original_write, original_append = _run.write_text, _atomic.LineLog.append

    def interrupt_at_the_fourth():
        writes.append(1)
        if len(writes) == 4:  # the second write of iteration 1, whichever comes second
            raise KeyboardInterrupt

    def write_text(path, text):
        if path.name == "best.toml":
            interrupt_at_the_fourth()
        original_write(path, text)

    def append(log, line):
        interrupt_at_the_fourth()
        original_append(log, line)

    monkeypatch.setattr(_run, "write_text", write_text)
    monkeypatch.setattr(_atomic.LineLog, "append", append)
    text = SEEDED_SPEC.replace("iterations = 0", "iterations = 3")
    out = tmp_path / "run"
    with pytest.raises(_atomic.Interrupted):
        _run.run_tune(_spec(tmp_path, text, base="arm_pd.toml"), out, echo=lambda m: None)
    with (out / "history.csv").open() as f:
        rows = list(csv.DictReader(f))
    best = (out / "best.toml").read_text().splitlines()[0]
    iteration, loss = best.removeprefix("# best so far: iteration ").split(", loss ")
    assert len(writes) == 4 and rows
    assert float(loss) <= min(float(r["loss"]) for r in rows) * (1 + 1e-6)
    assert int(iteration) >= max(int(r["iteration"]) for r in rows)


def test_the_loss_axis_is_plain_within_a_decade_and_logarithmic_beyond():
    from robust_adp.app._figures import subplots
    from robust_adp.app.tune._run import _loss_axis

    fig, ax = subplots(figsize=(4, 3))
    ax.plot([0, 1, 2], [2.0, 1.9975, 1.9950])
    _loss_axis(ax, [2.0, 1.9975, 1.9950])
    fig.canvas.draw()
    labels = [t.get_text() for t in ax.get_yticklabels() if t.get_text()]
    assert ax.get_yscale() == "linear" and labels
    assert all("times" not in t and "10^" not in t and "e" not in t for t in labels), labels
    fig, ax = subplots(figsize=(4, 3))
    _loss_axis(ax, [2.0, 0.1])
    assert ax.get_yscale() == "log"


def test_the_figures_mark_the_best_iteration(tmp_path):
    from robust_adp.app.tune._run import _plot
    from robust_adp.tune._optimise import Iteration

    history = [
        Iteration(k, loss, {"k": 1.0 + k}, {"k": 0.0}, 0.0, 1.0, 0, 0.1)
        for k, loss in enumerate([3.0, 2.0, 2.5])
    ]
    drawn = {}

    def stage(path):
        drawn[path.name] = path
        return path

    import matplotlib.figure

    figures = []
    original = matplotlib.figure.Figure.savefig
    matplotlib.figure.Figure.savefig = lambda fig, *a, **k: figures.append(fig)
    try:
        _plot(history, ["k"], tmp_path, stage, {})
    finally:
        matplotlib.figure.Figure.savefig = original
    assert len(figures) == 2
    for figure in figures:  # the loss, then the parameter: 2.0 at iteration 1 in both
        for ax in figure.axes:
            (best,) = [line for line in ax.lines if line.get_label() == "best (tuned.toml)"]
            assert list(best.get_xdata()) == [1] and list(best.get_ydata()) == [2.0]


# --- Every aggregate, a normalised objective, Monte Carlo scenarios, a run from t0 != 0 -------


@pytest.mark.parametrize(("aggregate", "reduce"), [("mean", np.mean), ("max", np.max)])
def test_a_normalised_objective_is_scaled_by_the_aggregate_of_the_scenarios(aggregate, reduce):
    """Each term divided by its value at the start, aggregated over the scenarios as the loss
    is (the worst case for `max`), so the initial loss is the sum of the weights."""
    terms = {"rmse": np.array([1.0, 4.0, 2.5]), "energy": np.array([30.0, 10.0, 20.0])}
    objective = MetricObjective({"rmse": 2.0, "energy": 0.5}, normalise=True)
    scaled = objective.with_scale(terms, aggregate)
    assert scaled.scale == {"rmse": float(reduce(terms["rmse"])), "energy": reduce(terms["energy"])}
    assert scaled.weights == objective.weights and scaled.normalise
    with pytest.raises(TuneError, match="objective.normalise: energy is 0 at the initial"):
        objective.with_scale({"rmse": terms["rmse"], "energy": np.zeros(3)}, aggregate)


# Forward Euler on fixed steps (the cheapest compile): the estimation error is then the Euler
# recursion e_k = d (1 - H dt)^k exactly (tests/test_simulate.py).
OBSERVED_SIM = SimulationSettings(
    t0=0.5, t1=1.5, solver="euler", adaptive=False, dt=0.05, sample_dt=0.05, output_dt=1.0
)
SCENARIO_DRAWS = MonteCarlo(3, (Normal("disturbance.amplitude", 1.0, 0.5),), seed=2)


def _observer_rms(scale):
    """`RMS_k (1 - H dt)^k`, `H = scale L g`: the observer's estimation error of
    `_nondegenerate.observed_regulator` over the samples of `OBSERVED_SIM`, per unit `d`."""
    factor = 1 - _nondegenerate.regulator_rate(scale) * 0.05
    return np.sqrt(np.mean(factor ** (2 * np.arange(21))))


@pytest.fixture(scope="module")
def worst_case_observer_tuning():
    loop = _nondegenerate.observed_regulator(drift=lambda x: -x)
    result = tune(
        loop,
        [TuneParameter("observer.gain.scale", name="scale")],
        MetricObjective({"observer_error": 1.0}, normalise=True),
        optax.adam(0.5),
        sim=OBSERVED_SIM,
        scenarios=[SCENARIO_DRAWS],
        aggregate="max",
        gradient="forward",
        iterations=1,
    )
    return loop, result


def test_a_worst_case_normalised_tuning_starts_at_one_and_follows_the_closed_form(
    worst_case_observer_tuning,
):
    """The observer's estimation error is `d_i (1 - H dt)^k` (Theorem 2.2, integrated by
    forward Euler) in each Monte Carlo scenario `d_i`, sampled from `t0 = 0.5`: normalised by
    its worst case at the start and aggregated by the worst case, the loss is
    `r(scale) / r(3)` with `r` the RMS of the powers, whatever the draws; its gradient is
    `r'(3) / r(3)`."""
    _, result = worst_case_observer_tuning
    assert result.initial_loss == pytest.approx(1.0, rel=1e-12)
    assert len(result.history) == 2
    # Adam's first step is the learning rate against the gradient's sign.
    best = result.best["scale"]
    assert best == pytest.approx(_nondegenerate.REGULATOR_SCALE + 0.5, abs=1e-6)
    expected = _observer_rms(best) / _observer_rms(_nondegenerate.REGULATOR_SCALE)
    assert result.best_loss == pytest.approx(expected, rel=1e-12)
    step = 1e-5
    slope = (_observer_rms(3.0 + step) - _observer_rms(3.0 - step)) / (2 * step)
    gradient = result.history[0].gradient["scale"]
    assert gradient == pytest.approx(slope / _observer_rms(3.0), rel=1e-8)


def test_the_tuned_loop_holds_the_best_values(worst_case_observer_tuning):
    loop, result = worst_case_observer_tuning
    assert result.best["scale"] != _nondegenerate.REGULATOR_SCALE
    assert float(result.loop.observer.gain.scale) == result.best["scale"]
    assert float(loop.observer.gain.scale) == _nondegenerate.REGULATOR_SCALE
    np.testing.assert_array_equal(result.loop.disturbance.amplitude, loop.disturbance.amplitude)


def test_tune_hands_the_optimiser_settings_to_minimise(monkeypatch):
    """What `tune` does not use itself reaches `minimise` as given (the optimiser loop is
    tested there); `aggregate`, `metrics` and the scenarios reach the loss; with
    `gradient = "forward"` the rollouts integrate Tsit5 as its forward-mode form."""
    from robust_adp.tune import _tune

    calls = []

    def recorded(loss, parameters, **settings):
        calls.append((loss, parameters, settings))
        return radp.TuneResult({"scale": 4.0}, 0.5, [], "iterations", 0, 0.0, "forward")

    monkeypatch.setattr(_tune, "minimise", recorded)
    loop = _nondegenerate.observed_regulator(drift=lambda x: -x)
    optimizer, metrics, callback = optax.sgd(0.1), MetricSettings(settle_fraction=0.3), print
    result = tune(
        loop,
        [TuneParameter("observer.gain.scale", name="scale", lower=1.0)],
        MetricObjective({"observer_error": 1.0}),
        optimizer,
        sim=SimulationSettings(t0=0.5, t1=1.5, sample_dt=0.05, output_dt=1.0),
        metrics=metrics,
        scenarios=[Grid("disturbance.amplitude", (0.5, 2.0))],
        aggregate="max",
        gradient="forward",
        iterations=7,
        checkpoints=11,
        rtol=1e-3,
        gtol=1e-4,
        patience=5,
        max_halvings=2,
        callback=callback,
        check_tolerance=0.05,
    )
    ((loss, parameters, settings),) = calls
    # Not normalised: no rescaling.
    assert settings.pop("rescale") is None
    assert settings == dict(optimizer=optimizer, iterations=7, gradient="forward",
                            checkpoints=11, rtol=1e-3, gtol=1e-4, patience=5, max_halvings=2,
                            callback=callback, check_tolerance=0.05)  # fmt: skip
    assert loss.aggregate == "max" and loss.metrics is metrics
    assert loss.rollout.scenarios == 2 and loss.rollout.sim.solver == "tsit5_unrolled"
    assert [(p.label, p.initial, p.lower) for p in parameters] == [("scale", 3.0, 1.0)]
    assert float(result.loop.observer.gain.scale) == 4.0


def test_a_tuned_parameter_with_equal_bounds_is_refused():
    from robust_adp.app.tune._spec import ParamSpec

    ParamSpec(path="controller.ks", lower=1.0, upper=1.5)
    with pytest.raises(ValueError, match="lower must be below upper"):
        ParamSpec(path="controller.ks", lower=1.0, upper=1.0)


def test_the_spec_sign_width_is_applied_after_its_set(tmp_path):
    # `read_tune_spec`: sign_width is the override `controller.sign_width=...` after `set`.
    text = SMOOTH_ARM.replace(
        'set = ["sim.t1=0.3"]', 'set = ["sim.t1=0.3", "controller.sign_width=0.5"]'
    )
    _, study = read_tune_spec(_spec(tmp_path, text))
    assert float(study.loop.controller.sign_width) == 0.05


def test_a_log_parameter_may_have_lower_zero_but_not_below():
    """`log = true` tunes log(value): a lower bound of 0 is no bound there (log 0 = -inf)
    and is accepted; a negative one is refused, as is a non-positive upper bound."""
    from robust_adp.app.tune._spec import ParamSpec

    assert ParamSpec(path="controller.ks", log=True, lower=0.0, upper=10.0).lower == 0.0
    with pytest.raises(ValueError, match="a log parameter needs lower >= 0"):
        ParamSpec(path="controller.ks", log=True, lower=-1.0)
    with pytest.raises(ValueError, match="a log parameter needs a positive upper bound"):
        ParamSpec(path="controller.ks", log=True, upper=0.0)


def test_a_targeted_term_without_a_weight_is_weighted_one():
    from robust_adp.app.tune._spec import ObjectiveSpec

    objective = ObjectiveSpec(targets={"rmse": 0.5, "energy": 2.0}, energy=3.0).objective()
    assert dict(objective.weights) == {"rmse": 1.0, "energy": 3.0}
    assert dict(objective.targets) == {"rmse": 0.5, "energy": 2.0}
