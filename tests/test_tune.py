"""Gain tuning: gradients through the rollout, the optimiser loop, bounds, failures, the CLI."""

import csv
import json
import math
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
from robust_adp import learning
from robust_adp.cli import main
from robust_adp.config import load_config
from robust_adp.sweep import SpecError
from robust_adp.tune import ConfigRollout, Parameter, TuneError, read_tune_spec, tune

from .conftest import CONFIGS

FORWARD = dfx.ForwardMode()
REVERSE = dfx.RecursiveCheckpointAdjoint()

SMOOTH_ARM = """
name = "grad_check"
base = "{base}"
set = [{set}]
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
[[param]]
path = "controller.beta"
name = "beta"
[[param]]
path = "controller.alpha.1"
name = "alpha_2"
"""

TIGHT = '"sim.rtol=1e-12", "sim.atol=1e-12"'
# Covariance resetting with phi1 close to lam(0): several resets in the first 50 ms.
RESETS = '"learner.covariance_policy=\'reset\'", "learner.phi0=300.0", "learner.phi1=0.5"'


def _spec(tmp_path, text, name="spec.toml", **fields):
    path = tmp_path / name
    path.write_text(text.format(base=(CONFIGS / "arm_rise.toml").as_posix(), **fields))
    return path


def _rollout(tmp_path, overrides):
    spec, base = read_tune_spec(_spec(tmp_path, SMOOTH_ARM, set=overrides))
    return ConfigRollout(spec, base)


def _gradient_check(rollout, rtol, modes=("reverse", "forward")):
    names = rollout.names
    x0 = jnp.array([rollout.initial[n] for n in names])

    def loss(x, adjoint):
        return rollout({n: x[i] for i, n in enumerate(names)}, adjoint)

    plain = jax.jit(lambda x: loss(x, FORWARD))
    central = []
    for i in range(len(names)):
        h = 1e-4 * abs(float(x0[i]))
        step = jnp.zeros_like(x0).at[i].set(h)
        central.append((float(plain(x0 + step)) - float(plain(x0 - step))) / (2 * h))
    central = np.array(central)
    assert np.all(np.abs(central) > 0), "every gain must matter, or the check is empty"
    if "reverse" in modes:
        reverse = jax.jit(jax.grad(lambda x: loss(x, REVERSE)))(x0)
        np.testing.assert_allclose(reverse, central, rtol=rtol)
    if "forward" in modes:
        forward = jax.jit(jax.jacfwd(lambda x: loss(x, FORWARD)))(x0)
        np.testing.assert_allclose(forward, central, rtol=rtol)


def test_gradients_agree_with_central_finite_differences(tmp_path):
    rollout = _rollout(tmp_path, f'"sim.t1=0.2", {TIGHT}')
    assert not rollout.has_events
    _gradient_check(rollout, rtol=1e-4)


@pytest.mark.slow
def test_gradients_through_covariance_resets_agree_with_finite_differences(tmp_path):
    """Reverse mode goes through the checkpointed loop of solves between events; the event
    times move with the gains and are differentiated through the root finder."""
    rollout = _rollout(tmp_path, f'"sim.t1=0.05", {TIGHT}, {RESETS}')
    assert rollout.has_events
    traj = radp.simulate(
        radp.config.build_loop(rollout.config),
        0.05,
        settings=radp.config.build_settings(rollout.config.sim),
    )
    assert int(traj.num_events) >= 2
    # Forward mode through events is the plain `lax` loop, as without events.
    _gradient_check(rollout, rtol=1e-4, modes=("reverse",))


def test_reverse_gradient_survives_a_rejected_trial_step_that_overflowed():
    """The TV-RISE arm at ks0 = 900, alpha0 = (2.7, 400), beta = 2.4: the first trial step
    overflows (|s| ~ 1e43, the critic's lam' is nan) and is rejected. Reverse mode pulled its
    zero cotangent back through the overflowed stages (0 * inf) and through the step times
    into `probing.t_off` (the jump that clips the steps), so the gradient with respect to
    every leaf was NaN while the loss was finite."""
    config = load_config(
        CONFIGS / "arm_tv_rise.toml",
        [
            "controller.sign_width=0.05",
            "controller.ks0=[900.0, 900.0]",
            "controller.alpha0=[2.7, 400.0]",
            "controller.beta=2.4",
            "sim.t1=0.01",
            "sim.output_dt=0.01",
        ],
    )
    dynamic, static = eqx.partition(radp.config.build_loop(config), eqx.is_inexact_array)
    settings = radp.config.build_settings(config.sim)

    def energy(dynamic):
        loop = eqx.combine(dynamic, static)
        traj = radp.simulate(loop, 0.01, settings=settings, output_dt=0.01, adjoint=REVERSE)
        return radp.metrics.energy(traj.plant_input), traj.num_rejected_steps

    (value, rejected), grad = jax.jit(jax.value_and_grad(energy, has_aux=True))(dynamic)
    assert np.isfinite(value) and rejected > 0
    for path, leaf in jax.tree_util.tree_leaves_with_path(grad):
        assert np.all(np.isfinite(leaf)), jax.tree_util.keystr(path)


@pytest.mark.slow
@pytest.mark.ci
def test_unrolled_tsit5_reverse_gradients_equal_diffrax_tsit5s(tmp_path):
    """Reverse mode recomputes every step on the backward pass and redoes accept/reject from
    the recomputation. With its stages inline the unrolled Tsit5 was recompiled there with
    other rounding, flipped borderline steps at these tolerances and gave gradients off by
    1e-4 to 5e-4; with the stages in a checkpointed loop the two solvers' reverse gradients
    agree to rounding (the steps are the same; measured 1e-11). Two reverse-mode compiles
    (2.5 min), so in the CI selection."""
    gradients = []
    for solver in ("tsit5", "tsit5_unrolled"):
        rollout = _rollout(tmp_path, f'"sim.t1=0.2", {TIGHT}, "sim.solver=\'{solver}\'"')
        names = rollout.names
        x0 = jnp.array([rollout.initial[n] for n in names])

        def loss(x, rollout=rollout, names=names):
            return rollout({n: x[i] for i, n in enumerate(names)}, REVERSE)

        gradients.append(np.asarray(jax.jit(jax.grad(loss))(x0)))
    np.testing.assert_allclose(gradients[1], gradients[0], rtol=1e-8)


def _linear_regulator(a=1.0, b=1.0, q=1.0, r=1.0, x0=1.0):
    """x' = a x + b u with the actor frozen (no learning): u = -2 b Wa x / r, a linear
    feedback whose cost c * int(q x^2 + r u^2) is minimal at the LQR gain."""
    learner = learning.ActorCritic(
        basis=learning.QuadraticBasis(1),
        state_weight=jnp.array([[q]]),
        control_weight=jnp.array([[r]]),
        kc=0.0,
        normaliser=1.0,
        ka1=0.0,
        ka2=0.0,
        actor_factor=1.0,
        cost_weight=0.5,
        critic_weights0=jnp.ones(1),
        actor_weights0=jnp.ones(1),
        covariance0=jnp.eye(1),
    )
    return radp.regulator(lambda x: a * x, lambda x: jnp.array([[b]]), learner, x0=[x0])


def _quadratic_cost(loop, t1, q=1.0, r=1.0):
    settings = radp.SolverSettings(rtol=1e-10, atol=1e-10)

    def loss(values, adjoint):
        tuned = eqx.tree_at(lambda l: l.learner.actor_weights0, loop, values["w"][None])
        traj = radp.simulate(tuned, t1, settings=settings, output_dt=t1, adjoint=adjoint)
        running = q * traj.tracking_error[:, 0] ** 2 + r * traj.plant_input[:, 0] ** 2
        return jnp.trapezoid(running, traj.sample_ts)

    return loss


# Reverse-mode gradients are checked against finite differences above; the closed-form
# optimum in reverse mode too is a slow test.
@pytest.mark.parametrize("gradient", [pytest.param("reverse", marks=pytest.mark.slow), "forward"])
def test_tuning_converges_to_the_lqr_gain(gradient):
    # a = b = q = r = 1: P = 1 + sqrt(2) solves 2aP - P^2 b^2 / r + q = 0, K* = b P / r,
    # so Wa* = K* r / (2 b) = P / 2 and the cost from x0 = 1 is P.
    riccati = 1 + math.sqrt(2)
    loss = _quadratic_cost(_linear_regulator(), t1=20.0)
    result = tune(
        loss,
        {"w": Parameter(initial=0.8, lower=0.55, upper=5.0)},
        optimizer=optax.sgd(0.5),
        iterations=60,
        gradient=gradient,
        rtol=1e-12,
        gtol=1e-9,
    )
    assert result.status == "converged"
    assert result.best["w"] == pytest.approx(riccati / 2, rel=1e-5)
    assert result.best_loss == pytest.approx(riccati, rel=1e-6)
    assert result.history[0].loss > result.best_loss * 1.05


def _outside_the_box(values, adjoint):
    return (values["w"] - 5.0) ** 2 + (jnp.log(values["g"]) - 3.0) ** 2


# The minimum of `_outside_the_box` (w = 5, g = e^3) lies outside this box.
BOX = {
    "w": Parameter(initial=0.0, lower=-1.0, upper=2.0),
    "g": Parameter(initial=1.0, lower=0.5, upper=4.0, log=True),
}


def test_bounds_hold_at_every_iteration():
    # The unconstrained minimum (w = 5) lies outside the box; log parameters stay positive.
    result = tune(
        _outside_the_box,
        BOX,
        optimizer=optax.adam(0.5),
        iterations=40,
    )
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
    result = tune(_cliff, {"w": Parameter(initial=0.0)}, optimizer=optax.sgd(0.4), iterations=30)
    assert result.rejected > 0
    assert any(it.rejected > 0 and it.step_scale < 1 for it in result.history)
    assert all(math.isfinite(it.loss) and it.values["w"] <= 3.0 for it in result.history)
    assert 2.9 < result.best["w"] <= 3.0


def test_a_run_whose_gradient_turns_non_finite_keeps_the_last_good_values():
    result = tune(
        _cliff,
        {"w": Parameter(initial=0.0)},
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
        tune(_cliff, {"w": Parameter(initial=4.0)}, iterations=3)


def test_a_failed_rollout_is_a_non_finite_loss(tmp_path):
    rollout = _rollout(tmp_path, '"sim.t1=0.3", "sim.max_steps=5"')
    value = jax.jit(lambda v: rollout(v, FORWARD))(
        {n: jnp.asarray(v) for n, v in rollout.initial.items()}
    )
    assert np.isnan(float(value))


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (("rmse = 1.0", "rmse = 1.0\nbogus = 2.0"), "objective.bogus: unknown key"),
        (('path = "controller.ks"', 'path = "controller.kss"'), "no such numeric config key"),
        (('path = "controller.ks"', 'path = "sim.t1"'), "not a parameter of the loop"),
        (('path = "controller.ks"', 'path = "error_system.a1"'), "a matrix"),
        (("energy = 1.0", "energy = -1.0"), "objective.energy"),
    ],
)
def test_bad_specs_get_one_line_errors(tmp_path, edit, message):
    text = SMOOTH_ARM.replace(*edit)
    with pytest.raises(SpecError, match=message) as error:
        _rollout_from_text(tmp_path, text)
    assert "\n" not in str(error.value)


def _rollout_from_text(tmp_path, text):
    spec, base = read_tune_spec(_spec(tmp_path, text, set='"sim.t1=0.3"'))
    return ConfigRollout(spec, base)


def test_unknown_optimiser_is_an_error():
    from robust_adp.tune import make_optimizer

    with pytest.raises(TuneError, match="optax has no optimiser 'adamm'"):
        make_optimizer("adamm", {"learning_rate": 0.1})


CLI_SPEC = """
name = "cli"
base = "{base}"
set = ["sim.t1=0.2", "sim.solver='dopri5'"]  # compiles in half the time of unrolled tsit5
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
[scenarios]
[[scenarios.axis]]
path = "initial.q.0"
values = [0.3, 0.5]
"""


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
    assert {"loss", "controller.ks", "controller.beta", "gradient_norm"} <= set(rows[0])
    report = json.loads((out / "result.json").read_text())
    assert report["scenarios"] == 2
    assert report["sign_width"] == 0.05
    assert report["initial_loss"] == pytest.approx(1.5)
    assert report["best_loss"] <= report["initial_loss"]
    assert set(report["before"]) == {"rmse", "energy"}
    tuned = load_config(out / "tuned.toml")
    assert tuned.controller.sign_width == 0.05
    assert tuned.controller.beta == pytest.approx(report["tuned"]["controller.beta"])
    np.testing.assert_allclose(tuned.controller.ks, report["tuned"]["controller.ks"])
    for name in ("loss.png", "parameters.png", "best.toml", "initial.toml"):
        assert (out / name).exists()


def test_cli_tune_bad_spec_exits_2(tmp_path):
    text = CLI_SPEC.replace("iterations = 3", "iterations = -1")
    result = CliRunner().invoke(main, ["tune", str(_spec(tmp_path, text)), "--out", "x"])
    assert result.exit_code == 2
    assert result.output.strip().startswith("error: iterations")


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
    result = tune(
        lambda values, adjoint: (values["w"] - 1.5) ** 2,
        {"w": Parameter(initial=0.0, lower=lower, upper=upper)},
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

    result = tune(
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
    parameters = {
        "w": Parameter(initial=2.0, lower=-1.0, upper=2.0),
        "g": Parameter(initial=10.0, lower=1.0, upper=10.0, log=True),
    }

    def loss(values, adjoint):
        return (values["w"] - 1.5) ** 2 + (values["g"] - 9.0) ** 2

    assert float(jnp.exp(jnp.log(10.0))) > 10.0
    result = tune(loss, parameters, optimizer=optax.sgd(0.01), iterations=1)
    assert result.history[0].gradient_norm == pytest.approx(math.hypot(1.0, 20.0), rel=1e-12)
    assert result.history[1].values["w"] == pytest.approx(2.0 - 0.01, rel=1e-12)
    assert result.history[1].values["g"] == pytest.approx(10.0 * math.exp(-0.2), rel=1e-12)


def test_a_log_parameter_takes_relative_steps():
    # adam's first step is -lr sign(gradient) in the optimiser's coordinate; for a log
    # parameter that multiplies the value by exp(-lr) or exp(lr), at any scale.
    def loss(values, adjoint):
        return (values["big"] / 10.0 - 1.0) ** 2 + (values["small"] * 1e3 - 5.0) ** 2

    result = tune(
        loss,
        {"big": Parameter(initial=1e3, log=True), "small": Parameter(initial=1e-3, log=True)},
        optimizer=optax.adam(0.05),
        iterations=1,
    )
    assert result.history[1].values["big"] == pytest.approx(1e3 * math.exp(-0.05), rel=1e-8)
    assert result.history[1].values["small"] == pytest.approx(1e-3 * math.exp(0.05), rel=1e-8)


def test_best_is_the_lowest_loss_in_the_history():
    # adam with a fixed step oscillates about the minimum, so the last iterate is not the best.
    def loss(values, adjoint):
        return (values["w"] - 1.0) ** 2

    result = tune(loss, {"w": Parameter(initial=-2.0)}, optimizer=optax.adam(0.3), iterations=30)
    losses = [it.loss for it in result.history]
    k = int(np.argmin(losses))
    assert 0 < k < len(losses) - 1
    assert losses[-1] > losses[k]
    assert result.best == result.history[k].values
    assert result.best_loss == losses[k]
    assert result.best_loss == pytest.approx((result.best["w"] - 1.0) ** 2, rel=1e-12)


@pytest.mark.parametrize(("aggregate", "expected"), [("mean", 1.75), ("max", 2.0)])
def test_scenarios_are_aggregated_by_mean_or_worst_case(tmp_path, aggregate, expected):
    # Weights rmse 1, energy 0.5, divided by the scales 2 and 1: the two scenarios' losses are
    # 1 / 2 + 0.5 * 2 = 1.5 and 4 / 2 + 0 = 2.
    text = CLI_SPEC.replace("energy = 0.5", f'energy = 0.5\naggregate = "{aggregate}"')
    spec, _ = read_tune_spec(_spec(tmp_path, text))
    assert spec.objective.aggregate == aggregate
    # Building the loops compiles; the aggregation needs only the spec, weights and scales.
    rollout = SimpleNamespace(
        spec=spec, weights=spec.objective.weights(), scale={"rmse": 2.0, "energy": 1.0}
    )
    terms = {"rmse": jnp.array([1.0, 4.0]), "energy": jnp.array([2.0, 0.0])}
    assert float(ConfigRollout.loss_of_terms(rollout, terms)) == pytest.approx(expected)


def test_patience_does_not_report_convergence_held_on_a_bound_worse_than_the_best():
    # adam passes close to w = 1 and its momentum then holds the iterate on the bound 1.5
    # (loss 0.25) for several iterations: the loss change there is exactly 0.
    result = tune(
        lambda values, adjoint: (values["w"] - 1.0) ** 2,
        {"w": Parameter(initial=-2.0, upper=1.5)},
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


def _tune_along(path, **settings):
    """`tune` of the loss 1 + w from w = 0.5 with an optimiser that moves w along `path`."""
    points = iter(path)
    scripted = optax.GradientTransformation(
        lambda params: optax.EmptyState(),
        lambda updates, state, params: (next(points) - params, state),
    )
    return tune(
        lambda values, adjoint: 1.0 + values["w"],
        {"w": Parameter(initial=0.5)},
        optimizer=scripted,
        **settings,
    )


def test_patience_counts_only_iterations_within_rtol_of_the_best():
    # A scripted optimiser moves w along the path below; the loss 1 + w goes 1.5, 1 (the
    # best), 1.15 three times (quiet, but more than rtol = 0.1 above the best), then 1.08
    # (within rtol of the best): the three quiet iterations near the best end at iteration 7.
    path = [0.0, 0.15, 0.15, 0.15, 0.08, 0.08, 0.08, 0.08, 0.08, 0.08]
    result = _tune_along(path, iterations=9, rtol=0.1, patience=3)
    assert [round(it.loss, 12) for it in result.history[:6]] == [1.5, 1.0, 1.15, 1.15, 1.15, 1.08]
    assert result.status == "converged"
    assert len(result.history) == 8
    assert result.best_loss == 1.0


def test_a_zero_free_gradient_on_a_bound_worse_than_the_best_is_not_convergence():
    # w^2 exp(-w^2): the start 0.2 has loss 0.038; one long sgd step crosses the hump to the
    # bound -2 (loss 4 e^-4 = 0.073), where the loss decreases outwards: pinned, free gradient
    # norm 0, and sgd stays there.
    result = tune(
        lambda values, adjoint: values["w"] ** 2 * jnp.exp(-(values["w"] ** 2)),
        {"w": Parameter(initial=0.2, lower=-2.0)},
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
        return tune(
            lambda values, adjoint: (values["w"] - 1.0) ** 2,
            {"w": Parameter(initial=0.0)},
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
    result = tune(_cliff, {"w": Parameter(initial=0.0)}, optimizer=optax.sgd(0.4), iterations=20)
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
    result = _tune_along(path, iterations=6, rtol=0.01, patience=2)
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


def _terms_trajectory(finite=True, ok=True):
    rng = np.random.default_rng(5)
    weights = rng.normal(size=(2, 8))
    critic = weights[0] if finite else np.full(8, np.nan)
    traj = SimpleNamespace(
        tracking_error=jnp.asarray(rng.normal(size=(11, 2))),
        plant_input=jnp.asarray(rng.normal(size=(11, 2))),
        estimation_error=jnp.asarray(rng.normal(size=(11, 3))),
        final_state=SimpleNamespace(
            learner=learning.ActorCriticState(
                critic_weights=jnp.asarray(critic),
                actor_weights=jnp.asarray(weights[1]),
                covariance=jnp.eye(8),
            )
        ),
        ok=jnp.asarray(ok),
        final_finite=jnp.asarray(finite),
        num_steps=jnp.asarray(7),
    )
    return traj


def test_objective_terms_are_the_metrics_of_the_trajectory():
    traj = _terms_trajectory()
    ideal = jnp.linspace(-1.0, 1.0, 8)
    terms = radp.tune.rollout_terms(traj, list(radp.tune.TERMS), jnp.array([1]), ideal)
    error = np.asarray(traj.tracking_error)[:, [1]]
    learner = traj.final_state.learner
    expected = {
        "rmse": np.sqrt(np.mean(error**2)),
        "energy": np.abs(np.asarray(traj.plant_input)).sum(),
        "critic_weight_error": np.linalg.norm(np.asarray(learner.critic_weights - ideal)),
        "actor_weight_error": np.linalg.norm(np.asarray(learner.actor_weights - ideal)),
        "terminal_error": abs(error[-1, 0]),
        "observer_error": np.sqrt(np.mean(np.sum(np.asarray(traj.estimation_error) ** 2, 1))),
    }
    assert set(terms) == set(expected) | {"num_steps"}
    for key, value in expected.items():
        assert float(terms[key]) == pytest.approx(value, rel=1e-13), key


@pytest.mark.parametrize("finite, ok", [(False, True), (True, False)])
def test_a_failed_or_non_finite_rollout_makes_every_term_nan(finite, ok):
    traj = _terms_trajectory(finite=finite, ok=ok)
    terms = radp.tune.rollout_terms(traj, ["rmse", "energy"], None, jnp.zeros(8))
    assert np.isnan(float(terms["rmse"])) and np.isnan(float(terms["energy"]))
