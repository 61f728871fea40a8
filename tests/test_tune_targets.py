"""A tuning objective that is a distance to given values (`MetricObjective(targets=...)`,
`[objective.targets]`): its value written out, its checks, and a regulator whose RMSE and
energy at a known gain are closed forms, recovered by tuning towards them."""

import math
from types import SimpleNamespace

import jax.numpy as jnp
import numpy as np
import optax
import pytest

from robust_adp import MetricSettings, SimulationSettings, learning
from robust_adp.app.tune import read_tune_spec
from robust_adp.tune import MetricObjective, TuneError, TuneParameter, metric_terms, tune

from . import test_tune
from .conftest import CONFIGS


def _trajectory():
    rng = np.random.default_rng(32)
    weights = rng.normal(size=(2, 8))
    return SimpleNamespace(
        tracking_error=jnp.asarray(rng.normal(size=(11, 2))),
        plant_input=jnp.asarray(rng.normal(size=(11, 2))),
        estimation_error=jnp.zeros((11, 2)),
        sample_ts=jnp.linspace(0.0, 1.0, 11),
        final_state=SimpleNamespace(
            learner=learning.ActorCriticState(
                critic_weights=jnp.asarray(weights[0]),
                actor_weights=jnp.asarray(weights[1]),
                covariance=jnp.eye(8),
            ),
            observer=None,
        ),
        ok=jnp.asarray(True),
        final_finite=jnp.asarray(True),
    )


def test_the_objective_is_the_weighted_squared_relative_distance():
    traj = _trajectory()
    ideal = np.linspace(-1.0, 1.0, 8)
    settings = MetricSettings(ideal_weights=ideal)
    rmse = np.sqrt(np.mean(np.sum(np.asarray(traj.tracking_error) ** 2, axis=1)))
    energy = np.abs(np.asarray(traj.plant_input)).sum()
    critic = np.linalg.norm(np.asarray(traj.final_state.learner.critic_weights) - ideal)
    objective = MetricObjective(
        {"rmse": 1.0, "energy": 2.0, "critic_weight_error": 0.5},
        targets={"rmse": 0.2, "energy": -3.0, "critic_weight_error": 0.05},
    )
    expected = (
        ((rmse - 0.2) / 0.2) ** 2
        + 2.0 * ((energy + 3.0) / 3.0) ** 2
        + 0.5 * ((critic - 0.05) / 0.05) ** 2
    )
    assert float(objective(traj, settings)) == pytest.approx(expected, rel=1e-13)
    # At the targets themselves the distance is zero.
    at = MetricObjective({"rmse": 1.0}, targets={"rmse": float(rmse)})
    assert float(at(traj, settings)) == pytest.approx(0.0, abs=1e-24)
    # Objectives with different targets are different static arguments of a compiled loss.
    assert hash(at) != hash(MetricObjective({"rmse": 1.0}, targets={"rmse": 1.0}))


@pytest.mark.parametrize(
    ("weights", "targets", "extra", "message"),
    [
        ({"rmse": 1.0}, {"energy": 1.0}, {}, "targets.energy: a target for a term with no weight"),
        ({"rmse": 1.0, "energy": 1.0}, {"rmse": 1.0}, {}, "no target for the weighted term energy"),
        ({"rmse": 1.0}, {"rmse": 0.0}, {}, "targets.rmse: must be finite and nonzero"),
        ({"rmse": 1.0}, {"rmse": math.nan}, {}, "targets.rmse: must be finite and nonzero"),
        ({"rmse": 1.0}, {"rmse": 1.0}, {"normalise": True}, "normalise: not with targets"),
        ({"rmse": 1.0}, {"rmse": 1.0}, {"scale": {"rmse": 2.0}}, "normalise: not with targets"),
    ],
)
def test_bad_targets_are_errors(weights, targets, extra, message):
    with pytest.raises(TuneError, match=message):
        MetricObjective(weights, targets=targets, **extra)


SPEC = """
name = "targets"
base = "{base}"
set = ["sim.t1=0.2"]
[objective]
{objective}
[[param]]
path = "controller.ks"
"""


def _read(tmp_path, objective):
    path = tmp_path / "spec.toml"
    base = (CONFIGS / "arm_rise.toml").as_posix()
    path.write_text(SPEC.replace("{base}", base).replace("{objective}", objective))
    return read_tune_spec(path)[0]


def test_a_spec_targets_table_weights_each_term_one_unless_given(tmp_path):
    spec = _read(tmp_path, "energy = 3.0\n[objective.targets]\nrmse = 0.2073\nenergy = 2.4767e6")
    objective = spec.objective.objective()
    assert objective.targets == {"rmse": 0.2073, "energy": 2.4767e6}
    assert objective.weights == {"rmse": 1.0, "energy": 3.0}
    assert not objective.normalise and objective.scale is None


@pytest.mark.parametrize(
    ("objective", "message"),
    [
        ("critic_weight_error = 1.0\n[objective.targets]\nrmse = 0.2", "critic_weight_error: a"),
        ("normalise = true\n[objective.targets]\nrmse = 0.2", "normalise: not with targets"),
        ("[objective.targets]\nbogus = 0.2", "targets.bogus: unknown term"),
        ("[objective.targets]\nrmse = '0.2'", "objective.targets.rmse"),
        ("[objective.targets]\nrmse = 0.0", "targets.rmse: must be finite and nonzero"),
    ],
)
def test_bad_spec_targets_are_one_line_errors(tmp_path, objective, message):
    with pytest.raises(TuneError, match=message) as caught:
        _read(tmp_path, objective)
    assert "\n" not in str(caught.value)


def _regulator():
    """x' = x + u, u = -(2 / R) Wa x with the actor frozen (ka1 = ka2 = 0, Wa = 1): with
    K = 2 / R, x(t) = exp(-(K - 1) t) from x(0) = 1 (`test_tune`'s regulator)."""
    return test_tune._regulator(x0=1.0)


def test_the_loss_tune_minimises_is_the_distance_to_the_targets():
    """At R = 1 (K = 2), x(t_i) = exp(-t_i) and u(t_i) = -2 x(t_i): the initial loss is the sum
    of the squared relative distances of that RMSE and E_T to the targets, in closed form."""
    sim = SimulationSettings(t1=1.0, rtol=1e-10, atol=1e-10, output_dt=1.0)
    ts = np.linspace(0.0, 1.0, 1001)
    targets = {"rmse": 0.4, "energy": 1300.0}
    result = tune(
        _regulator(),
        [TuneParameter("learner.R.0.0", lower=0.1, upper=2.0, log=True, name="R")],
        MetricObjective({"rmse": 1.0, "energy": 2.0}, targets=targets),
        optax.sgd(0.1),
        sim=sim,
        iterations=0,
    )
    rmse, energy = math.sqrt(np.mean(np.exp(-2 * ts))), 2 * np.exp(-ts).sum()
    expected = ((rmse - 0.4) / 0.4) ** 2 + 2 * ((energy - 1300.0) / 1300.0) ** 2
    assert result.initial_loss == pytest.approx(expected, rel=1e-6)


@pytest.mark.slow
@pytest.mark.ci
@pytest.mark.parametrize("gradient", ["forward", "reverse"])
def test_tuning_towards_closed_form_targets_recovers_the_gain(gradient):
    # At R* = 0.5 (K = 4) the samples are x(t_i) = exp(-3 t_i) and u(t_i) = -4 x(t_i), so the
    # RMSE is sqrt(mean exp(-6 t_i)) and E_T = 4 sum exp(-3 t_i) over the 1 ms grid.
    sim = SimulationSettings(t1=1.0, rtol=1e-10, atol=1e-10, output_dt=1.0)
    ts = np.linspace(0.0, 1.0, 1001)
    targets = {"rmse": math.sqrt(np.mean(np.exp(-6 * ts))), "energy": 4 * np.exp(-3 * ts).sum()}
    result = tune(
        _regulator(),
        [TuneParameter("learner.R.0.0", lower=0.1, upper=2.0, log=True, name="R")],
        MetricObjective({"rmse": 1.0, "energy": 1.0}, targets=targets),
        optax.sgd(0.6),
        sim=sim,
        gradient=gradient,
        iterations=40,
        rtol=1e-12,
        gtol=1e-9,
    )
    assert result.history[0].values == {"R": 1.0}
    assert result.best["R"] == pytest.approx(0.5, rel=1e-6)
    assert result.best_loss < 1e-9 < 0.1 < result.initial_loss


@pytest.mark.parametrize("reduction", ["norm", "mean", "sum"])
def test_the_rmse_term_follows_the_metric_settings(reduction):
    """A tuning objective's RMSE is the one [metrics] defines: its reduction and window."""
    traj = _trajectory()
    settings = MetricSettings(rmse_reduction=reduction, rmse_window=(0.2, 0.6))
    error = np.asarray(traj.tracking_error)[2:7]  # t = 0.2, ..., 0.6 of the 0.1 s grid
    per = np.mean(error**2, axis=0)
    expected = {
        "norm": np.sqrt(per.sum()),
        "mean": np.sqrt(per.mean()),
        "sum": np.sqrt(per).sum(),
    }[reduction]
    assert float(metric_terms(traj, ["rmse"], settings)["rmse"]) == pytest.approx(expected)
