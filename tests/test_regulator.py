"""The public API on a user's system whose optimal value function is known in closed form."""

import json

import diffrax as dfx
import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest
import xarray as xr

import robust_adp as radp
from robust_adp import learning, probing


def drift(x):
    x1, x2 = x
    return jnp.array([-x1 + x2, -0.5 * x1 - 0.5 * x2 * (1 - (jnp.cos(2 * x1) + 2) ** 2)])


def input_matrix(x):
    return jnp.array([[0.0], [jnp.cos(2 * x[0]) + 2]])


# Vamvoudakis & Lewis (2010), Example 2: with cost x'x + u'u the optimal value is
# V* = 0.5 x1^2 + x2^2, i.e. W = [0.5, 0, 1] on the basis [x1^2, x1 x2, x2^2], and
# u* = -(cos 2x1 + 2) x2.
W_OPTIMAL = np.array([0.5, 0.0, 1.0])


def make_learner(**overrides):
    options = dict(
        basis=learning.QuadraticBasis(2),
        Q=jnp.eye(2),
        R=jnp.eye(1),
        kc=100.0,
        normaliser=1.0,
        ka1=1.0,
        ka2=1.0,
        actor_factor=0.5,
        cost_weight=1.0,
        critic_weights0=jnp.ones(3),
        actor_weights0=jnp.ones(3),
        covariance0=100 * jnp.eye(3),
    )
    return learning.ActorCritic(**{**options, **overrides})


def test_closed_form_value_solves_the_hjb():
    learner = make_learner()
    loop = radp.regulator(drift, input_matrix, learner, x0=[1.0, 1.0])
    for x in np.random.default_rng(0).normal(size=(20, 2)):
        signals = loop.error_system(loop.model, jnp.asarray(x), loop.reference, jnp.zeros(0))
        delta = learner.bellman_error(signals, jnp.asarray(W_OPTIMAL), jnp.asarray(W_OPTIMAL))[0]
        assert abs(float(delta)) < 1e-12


@pytest.fixture(scope="module")
def learned():
    exploration = probing.SumOfSinusoidsProbing(
        amplitude=[[2.0, 2.0, 2.0, 2.0]], frequency=[[1.0, 3.3, 7.1, 11.7]], t_off=80.0
    )
    loop = radp.regulator(drift, input_matrix, make_learner(), x0=[1.0, 1.0], probing=exploration)
    controller = dfx.PIDController(rtol=1e-8, atol=1e-8)
    return eqx.filter_jit(radp.simulate)(loop, 100.0, stepsize_controller=controller, output_dt=0.5)


def test_critic_and_actor_converge_to_the_optimal_weights(learned):
    assert learned.ok
    np.testing.assert_allclose(learned.final_state.learner.critic_weights, W_OPTIMAL, atol=0.02)
    np.testing.assert_allclose(learned.final_state.learner.actor_weights, W_OPTIMAL, atol=0.02)


def test_the_state_is_regulated_after_exploration_stops(learned):
    assert float(jnp.linalg.norm(learned.final_state.plant)) < 1e-4


def test_a_run_of_a_user_system_writes_a_complete_run_directory(tmp_path):
    """`run_config`/`write_run` take any study, not only a shipped config: the regulator's run
    directory has its metrics, trajectory and the generic figures (errors, input, weights)."""
    from robust_adp import MetricSettings, SimulationSettings
    from robust_adp.app._run import run_config, write_run
    from robust_adp.app.config import Study

    loop = radp.regulator(drift, input_matrix, make_learner(), x0=[1.0, 1.0])
    sim = SimulationSettings(t1=0.5, rtol=1e-6, atol=1e-6, output_dt=0.05)
    study = Study(loop=loop, sim=sim, metrics=MetricSettings(), description="regulator", raw={})
    run = run_config(study)
    out = write_run(run, tmp_path / "regulator")
    assert run.metrics["status"] == "ok"
    # Traced and compiled in this call: the nested traces inside the solve's count once.
    assert 0 < run.metrics["compile_time_s"] <= run.metrics["wall_time_s"]
    assert run.metrics["simulate_time_s"] >= 0
    names = {p.name for p in out.iterdir()}
    assert {"metrics.json", "trajectory.nc", "errors.png", "input.png"} <= names
    assert {"critic_weights.png", "actor_weights.png"} <= names
    # A study built in Python records its settings' values as its resolved config.
    with xr.open_dataset(out / "trajectory.nc", engine="h5netcdf") as dataset:
        resolved = json.loads(dataset.attrs["resolved_config"])
    assert resolved["sim"]["t1"] == 0.5 and resolved["sim"]["output_dt"] == 0.05
    assert resolved["metrics"]["settle_fraction"] == MetricSettings().settle_fraction
