"""Gain tuning: gradients through the rollout, the optimiser loop, bounds, failures, the CLI."""

import csv
import json
import math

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


def test_bounds_hold_at_every_iteration():
    # The unconstrained minimum (w = 5) lies outside the box; log parameters stay positive.
    def loss(values, adjoint):
        return (values["w"] - 5.0) ** 2 + (jnp.log(values["g"]) - 3.0) ** 2

    result = tune(
        loss,
        {
            "w": Parameter(initial=0.0, lower=-1.0, upper=2.0),
            "g": Parameter(initial=1.0, lower=0.5, upper=4.0, log=True),
        },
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
