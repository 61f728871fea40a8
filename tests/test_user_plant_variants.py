"""A user's Euler-Lagrange plant all the way through: sweeps, Monte Carlo draws,
sensitivities and tuning over the entries of its `parameters` and their elements, the check
of its inertia at the initial state, and its learner's weights labelled by the basis terms.

The plant is a cart-pendulum (`tests._user_plants.cart_pendulum_*`), built once from a config
and once in Python, under RISE and the actor-critic with a `PolynomialBasis` over `[e1, s]`.
"""

import dataclasses
import itertools
import textwrap

import jax.numpy as jnp
import numpy as np
import pytest
import xarray as xr
from click.testing import CliRunner

import robust_adp as radp
from robust_adp import (
    SimulationSettings,
    controllers,
    error_systems,
    learning,
    metrics,
    plants,
    references,
)
from robust_adp.app import sweep_dataset
from robust_adp.app._figures import run_figures
from robust_adp.app._run import run_config, trajectory_dataset
from robust_adp.app.cli import main
from robust_adp.app.config import load_config
from robust_adp.tune import TuneError

from . import _arm, _user_plants

PARAMETERS = {"mc": 1.0, "mp": 0.3, "l": 0.5, "b": [0.1, 0.05]}
Q0 = [0.1, 0.2]
# The labels of X = [e1, s, t] the sliding-variable error system gives the cart's coordinates.
X_LABELS = ("e_cart", "e_pole", "s_cart", "s_pole")
T1 = 0.5
SIM = SimulationSettings(t1=T1, rtol=1e-7, atol=1e-7, sample_dt=1e-3, output_dt=0.05)
TIGHT = dataclasses.replace(SIM, rtol=1e-10, atol=1e-10)

PLANT_TABLE = """
kind = "euler_lagrange"
dimension = 2
M = "tests._user_plants:cart_pendulum_mass_matrix"
G = "tests._user_plants:cart_pendulum_gravity"
F = "tests._user_plants:viscous_friction"
parameters = { mc = 1.0, mp = 0.3, l = 0.5, b = [0.1, 0.05] }
labels = ["cart", "pole"]
units = ["m", "rad"]
"""
# An explicit model, so that `--set plant...` leaves the learner's model nominal, as a
# sweep of the plant's values does.
CONFIG = f"""
description = "a cart-pendulum under RISE and the actor-critic"
[plant]
{PLANT_TABLE}
[model]
{PLANT_TABLE}
[initial]
q = [0.1, 0.2]
dq = [0.0, 0.0]

[reference]
kind = "function"
function = "tests._user_plants:circle_reference"
parameters = {{ a = 0.2 }}

[error_system]
kind = "sliding_variable"
a1 = [[5.0, 0.0], [0.0, 5.0]]

[controller]
kind = "rise"
ks = [20.0, 20.0]
alpha = [2.0, 2.0]
beta = [1.0, 1.0]
sign_width = 0.05                  # tanh(s / 0.05): an exact sgn chatters at tight tolerances

[learner]
kind = "actor_critic"
basis = {{ kind = "polynomial", variables = [0, 1, 2, 3], degree = 2 }}
Q_on = ["e1", "s"]
Q = [[10.0, 0.0, 0.0, 0.0], [0.0, 10.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
R = [[1.0, 0.0], [0.0, 1.0]]
kc = 20.0
normaliser = 1.0
ka1 = 0.02
ka2 = 2.0
actor_factor = 1.0
cost_weight = 0.5
critic_weights0 = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0]
actor_weights0 = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0]
covariance0 = [10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0]

[sim]
t1 = {T1}
rtol = 1e-7
atol = 1e-7
output_dt = 0.05
"""

SPEC = """
name = "cart"
base = "cart.toml"
chunk_size = 6

[[axis]]
path = "plant.parameters.mc"
values = [-0.5, 1.0, 2.0]

[[axis]]
path = "plant.parameters.b.0"
values = [0.1, 0.4]

[monte_carlo]
samples = 2
seed = 4
[[monte_carlo.param]]
path = "plant.parameters.mp"
percent = 20.0
"""


def invoke(args):
    return CliRunner().invoke(main, [str(a) for a in args], env={"ROBUST_ADP_CACHE": ""})


def strings(variable) -> np.ndarray:
    """A string variable's values as a NumPy array of `str` (zarr reads them as StringDType)."""
    return np.array(variable.values.tolist(), dtype=str)


def smallest_eigenvalue(mc, mp, length, q1):
    """The smallest eigenvalue of the cart-pendulum's `M(q)`, written out again in NumPy."""
    coupling = mp * length * np.cos(q1)
    return np.linalg.eigvalsh(np.array([[mc + mp, coupling], [coupling, mp * length**2]]))[0]


def refusal(mc, mp, length=0.5):
    """The plant's reason for refusing a variant with these masses, at the initial state."""
    smallest = smallest_eigenvalue(mc, mp, length, Q0[1])
    return (
        f"plant (EulerLagrangeSystem): M(q0): must be positive definite (smallest eigenvalue "
        f"{smallest:.3g}) at q0 = [0.1, 0.2]"
    )


def cart(**values):
    return plants.EulerLagrangeSystem(
        2,
        M=_user_plants.cart_pendulum_mass_matrix,
        G=_user_plants.cart_pendulum_gravity,
        F=_user_plants.viscous_friction,
        parameters=PARAMETERS | values,
        labels=("cart", "pole"),
        units=("m", "rad"),
    )


def python_loop(plant=None, initial=None, learner=True) -> radp.ClosedLoop:
    """The config's loop, built in Python as a user would (the model kept nominal); without
    its `learner` (which most of the compile time is for) where that is False."""
    weights0 = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 1.0]
    actor_critic = learning.ActorCritic(
        basis=learning.PolynomialBasis(variables=(0, 1, 2, 3), degree=2),
        Q_on=("e1", "s"),
        Q=np.diag([10.0, 10.0, 1.0, 1.0]),
        R=np.eye(2),
        kc=20.0,
        normaliser=1.0,
        ka1=0.02,
        ka2=2.0,
        actor_factor=1.0,
        cost_weight=0.5,
        critic_weights0=weights0,
        actor_weights0=weights0,
        covariance0=[10.0] * 10,
    )
    return radp.ClosedLoop(
        plant=cart() if plant is None else plant,
        model=cart(),
        reference=references.FunctionReference(_user_plants.circle_reference, {"a": 0.2}),
        error_system=error_systems.SlidingVariableErrorSystem(a1=5.0 * jnp.eye(2)),
        initial=plants.MechanicalState(q=jnp.array(Q0), dq=jnp.zeros(2))
        if initial is None
        else initial,
        controller=controllers.RISE(
            ks=[20.0, 20.0], alpha=[2.0, 2.0], beta=[1.0, 1.0], sign_width=0.05
        ),
        learner=actor_critic if learner else learning.NoLearner(),
    )


def single_run(loop, sim) -> np.ndarray:
    """`[rmse, energy]` of `loop` run alone, and `|Wc|` where it learns (one compile per
    tolerance and loop structure)."""
    options = sim.without_reverse_mode().simulate_options() | {"output_dt": sim.t1}
    traj = _arm.simulate(loop, sim.t1, **options)
    out = [metrics.rmse(traj.tracking_error), metrics.energy(traj.plant_input)]
    if traj.final_state.learner is not None:
        out.append(np.linalg.norm(traj.final_state.learner.critic_weights))
    return np.array(out)


def assert_within_solver_error(got: np.ndarray, loops: list) -> None:
    """Each row of `got` (a sweep's `sweep_rows` per variant) is the single run of its loop
    to within that run's own error (against rtol 1e-10), and the variants differ from each
    other by far more than that (a variant in the wrong place would fail)."""
    single = np.array([single_run(loop, SIM) for loop in loops])
    tight = np.array([single_run(loop, TIGHT) for loop in loops])
    own_error = np.max(np.abs(single - tight) / np.abs(tight), axis=0)
    gap = np.max(np.abs(got - single) / np.abs(single), axis=0)
    # Lockstep's common steps differ from each run's own: agreement at the solver's error.
    assert np.all(gap <= 10 * own_error + 1e-12), (gap, own_error)
    spread = np.min(np.abs(np.diff(np.sort(tight[:, 0]))) / tight[1:, 0])
    assert spread > 100 * (gap[0] + 10 * own_error[0]), (spread, gap, own_error)


def sweep_rows(data) -> np.ndarray:
    """`[rmse, energy]` of every variant of a sweep, in C order over its grid, and `|Wc|`
    where its loop learns."""
    columns = [data["rmse"].values.ravel(), data["energy"].values.ravel()]
    if "final_critic_weights" in data:
        columns.append(np.linalg.norm(data["final_critic_weights"].values, axis=-1).ravel())
    return np.stack(columns, axis=1)


@pytest.fixture(scope="module")
def cart_config(tmp_path_factory):
    directory = tmp_path_factory.mktemp("cart")
    (directory / "cart.toml").write_text(CONFIG)
    (directory / "spec.toml").write_text(textwrap.dedent(SPEC))
    return directory


@pytest.fixture(scope="module")
def spec_sweep(cart_config):
    out = cart_config / "out"
    result = invoke(["sweep", cart_config / "spec.toml", "--out", out])
    assert result.exit_code == 0, result.output
    with xr.open_zarr(out / "results.zarr", consolidated=False) as stored:
        return stored.load()


@pytest.mark.slow
@pytest.mark.ci
def test_a_spec_sweeps_a_user_plants_parameters_and_their_elements(cart_config, spec_sweep):
    """`plant.parameters.mc` and `plant.parameters.b.0` as grid axes and
    `plant.parameters.mp` as percent draws, from the command line: every valid variant's
    metrics are those of a single run of the config with the same values `--set`, to within
    the solver's error; a negative cart mass (an indefinite `M(q0)`) is `invalid` with the
    plant's reason and its smallest eigenvalue, and runs nothing."""
    data = spec_sweep
    assert dict(data["status"].sizes) == {"mc": 3, "b_0": 2, "sample": 2}
    np.testing.assert_array_equal(data["mc"], [-0.5, 1.0, 2.0])
    np.testing.assert_array_equal(data["b_0"], [0.1, 0.4])
    # Percent draws by the documented rule, around the config's own mp = 0.3.
    draws = 0.3 * (1 + np.random.default_rng(4).uniform(-1, 1, size=2) * 20.0 / 100)
    np.testing.assert_array_equal(data["mp"].values, draws)
    assert data["mp"].dims == ("sample",)
    status, reasons = strings(data["status"]), strings(data["invalid_reason"])
    assert (status[0] == "invalid").all() and (status[1:] == "ok").all(), status
    for i, mp in enumerate(draws):
        assert list(reasons[0, :, i]) == [refusal(-0.5, mp)] * 2
    assert (reasons[1:] == "").all()
    assert np.isnan(data["rmse"].values[0]).all()
    loops, rows = [], sweep_rows(data.isel(mc=slice(1, None)))
    for mc, b0, mp in itertools.product([1.0, 2.0], [0.1, 0.4], draws):
        values = [f"plant.parameters.mc={mc!r}", f"plant.parameters.b=[{b0!r}, 0.05]"]
        values.append(f"plant.parameters.mp={float(mp)!r}")
        study = load_config(cart_config / "cart.toml", values)
        assert float(study.loop.model.parameters["mc"]) == 1.0  # the model stays nominal
        loops.append(study.loop)
    assert_within_solver_error(rows, loops)


@pytest.fixture(scope="module")
def python_sweep():
    axes = [
        radp.Grid("plant.parameters.mp", [-0.1, 0.25, 0.4]),
        radp.MonteCarlo(2, [radp.Uniform("plant.parameters.b.1", 0.0, 0.5)], seed=1),
    ]
    return sweep_dataset(python_loop(learner=False), axes, sim=SIM)


@pytest.mark.slow
@pytest.mark.ci
def test_radp_sweep_over_a_user_plants_parameters_equals_single_runs(python_sweep):
    """`radp.sweep` over a Python loop: a grid of `plant.parameters.mp` and Monte Carlo draws
    of the element `plant.parameters.b.1`; each valid variant equals the loop built with
    those parameters by the plant's constructor, run alone, to within the solver's error; a
    negative pendulum mass is `invalid` with the plant's reason."""
    data = python_sweep
    assert dict(data["status"].sizes) == {"mp": 3, "sample": 2}
    draws = np.random.default_rng(1).uniform(0.0, 0.5, size=2)
    np.testing.assert_array_equal(data["b_1"].values, draws)
    assert list(strings(data["status"]).ravel()) == ["invalid"] * 2 + ["ok"] * 4
    assert list(strings(data["invalid_reason"])[0]) == [refusal(1.0, -0.1)] * 2
    loops = [
        python_loop(cart(mp=mp, b=[0.1, b1]), learner=False)
        for mp, b1 in itertools.product([0.25, 0.4], draws)
    ]
    assert_within_solver_error(sweep_rows(data.isel(mp=slice(1, None))), loops)


@pytest.mark.slow
@pytest.mark.ci
def test_sensitivities_to_a_user_plants_parameter_agree_with_central_differences():
    """d(rmse)/d(mp) and d(energy)/d(b.0) by forward mode through the dict entries, against
    central differences of single runs of plants built with the shifted values."""
    loop = python_loop(learner=False)
    axes = [radp.Grid("plant.parameters.mp", [0.3]), radp.Grid("plant.parameters.b.0", [0.1])]
    data = sweep_dataset(loop, axes, sim=TIGHT, sensitivities=True)
    assert list(data["parameter"].values) == ["mp", "b_0"]

    def run(mp, b0):
        return single_run(python_loop(cart(mp=mp, b=[b0, 0.05]), learner=False), TIGHT)

    fd_mp = (run(0.3 + 1e-4, 0.1) - run(0.3 - 1e-4, 0.1)) / 2e-4
    fd_b0 = (run(0.3, 0.1 + 1e-4) - run(0.3, 0.1 - 1e-4)) / 2e-4
    for key, k in (("d_rmse", 0), ("d_energy", 1)):
        got = data[key].values.reshape(2)
        np.testing.assert_allclose(got, [fd_mp[k], fd_b0[k]], rtol=1e-4)


def test_a_tuning_start_or_scenario_its_plant_refuses_is_refused_before_compiling():
    """A tuned user plant parameter that makes `M(q0)` indefinite, and a scenario that does,
    are one-line `TuneError`s with the plant's reason, before anything is traced."""
    loop = python_loop()
    objective = radp.MetricObjective({"rmse": 1.0})
    with pytest.raises(TuneError) as refused:
        radp.tune(loop, [radp.TuneParameter("plant.parameters.mc", -0.5)], objective, sim=SIM)
    assert str(refused.value) == "param: the initial values are refused: " + refusal(-0.5, 0.3)
    # The scenarios are checked where `tune` builds its rollouts (built here alone, so that a
    # scenario let through is not compiled).
    from robust_adp.tune._tune import Rollout

    scenarios = [radp.Grid("plant.parameters.mp", [0.3, -0.1])]
    with pytest.raises(TuneError) as refused:
        Rollout(loop, [radp.TuneParameter("controller.beta")], SIM, scenarios)
    assert str(refused.value) == "scenarios: a scenario is refused: " + refusal(1.0, -0.1)


def test_an_indefinite_user_inertia_is_refused_with_exit_2_and_one_line(cart_config, tmp_path):
    """`run` of the cart with a negative cart mass: exit 2, one line naming the plant and the
    smallest eigenvalue of `M(q0)`, nothing written."""
    out = tmp_path / "run"
    result = invoke(
        ["run", cart_config / "cart.toml", "--set", "plant.parameters.mc=-0.5", "--out", out]
    )
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    assert result.stderr.splitlines() == ["error: " + refusal(-0.5, 0.3)]
    assert not out.exists()


def test_the_inertia_is_checked_at_the_loops_initial_state():
    """The same plant is accepted where `M(q0)` is positive definite and refused at an
    initial state where it is not (`mc + mp sin^2 q1 > 0` fails only near q1 = 0 for a
    negative `mc > -mp`), and a non-symmetric `M` is refused."""
    plant = cart(mc=-0.2)  # M is positive definite where sin^2 q1 > 2/3
    upright = plants.MechanicalState(q=jnp.array([0.0, 1.4]), dq=jnp.zeros(2))
    loop = python_loop(plant, upright)
    with pytest.raises(ValueError) as refused:
        dataclasses.replace(loop, initial=plants.MechanicalState(jnp.zeros(2), jnp.zeros(2)))
    smallest = smallest_eigenvalue(-0.2, 0.3, 0.5, 0.0)
    assert str(refused.value) == (
        f"plant (EulerLagrangeSystem): M(q0): must be positive definite (smallest eigenvalue "
        f"{smallest:.3g}) at q0 = [0., 0.]"
    )
    skewed = plants.EulerLagrangeSystem(
        2, M=lambda q, p: jnp.array([[1.0, p["c"]], [0.0, 1.0]]), parameters={"c": 0.5}
    )
    with pytest.raises(ValueError, match=r"^model \(EulerLagrangeSystem\): M\(q0\): must be sym"):
        dataclasses.replace(loop, model=skewed)


def test_a_control_affine_system_checks_its_functions_and_its_initial_state():
    """Shapes of `f` and `g` when it is built; `f(x0)`, `g(x0)` finite when a loop is."""

    def f(x):
        return jnp.array([x[1], -x[0] / x[1]])

    def g(x):
        return jnp.array([[0.0], [1.0]])

    with pytest.raises(ValueError, match=r"^drift: must return shape \(2,\), got \(3,\)"):
        plants.ControlAffineSystem(lambda x: jnp.zeros(3), g, 2)
    with pytest.raises(ValueError, match=r"^input_matrix: must return shape \(2, m\)"):
        plants.ControlAffineSystem(f, lambda x: jnp.ones(2), 2)
    with pytest.raises(ValueError, match="^state_dim: must be a positive integer"):
        plants.ControlAffineSystem(f, g, 0)
    learner = learning.ActorCritic(
        basis=learning.QuadraticBasis(2), Q=np.eye(2), R=np.eye(1), kc=1.0, normaliser=1.0,
        ka1=1.0, ka2=1.0, actor_factor=0.5, cost_weight=1.0, critic_weights0=np.ones(3),
        actor_weights0=np.ones(3), covariance0=np.ones(3),
    )  # fmt: skip
    assert radp.regulator(f, g, learner, x0=[1.0, 1.0]).plant.state_dim == 2
    with pytest.raises(ValueError) as refused:
        radp.regulator(f, g, learner, x0=[1.0, 0.0])
    assert str(refused.value) == (
        "plant (ControlAffineSystem): drift: f(x0) is not finite at x0 = [1., 0.], got [  0., -inf]"
    )


@pytest.mark.slow
@pytest.mark.ci
def test_weights_are_labelled_by_the_basis_terms_in_the_sweep(spec_sweep):
    """The `weight` coordinate of the sweep's results: the monomials of the basis over the
    labels of `X`, in `itertools.combinations_with_replacement` order."""
    expected = [
        " ".join(f"{n}^{k}" if k > 1 else n for n, k in _counts(terms))
        for terms in itertools.combinations_with_replacement(X_LABELS, 2)
    ]
    assert list(strings(spec_sweep["weight"])) == expected
    assert expected[:4] == ["e_cart^2", "e_cart e_pole", "e_cart s_cart", "e_cart s_pole"]


def _counts(terms):
    """`(name, power)` for each distinct name in `terms`, in order of first appearance."""
    return [(name, terms.count(name)) for name in dict.fromkeys(terms)]


@pytest.fixture(scope="module")
def cart_run(cart_config):
    study = load_config(cart_config / "cart.toml", ["sim.t1=0.2"])
    run = run_config(study)
    assert run.metrics["status"] == "ok"
    dataset = trajectory_dataset(run)
    return run.metrics, dataset, run_figures(dataset, run.metrics)


@pytest.mark.slow
@pytest.mark.ci
def test_weights_are_labelled_by_the_basis_terms_in_a_run(cart_run):
    """`metrics.json`'s `weight_labels`, the `weight` coordinate of `trajectory.nc` and the
    legends of the weight figures all name each weight by its basis term."""
    run_metrics, dataset, figures = cart_run
    expected = list(learning.PolynomialBasis((0, 1, 2, 3), 2).term_labels(X_LABELS))
    assert run_metrics["weight_labels"] == expected
    assert list(dataset["weight"].values) == expected
    assert dataset["state.learner.critic_weights"].dims == ("time", "weight")
    for name in ("critic_weights", "actor_weights"):
        legend = figures[name].axes[0].get_legend()
        assert [text.get_text() for text in legend.get_texts()] == expected, name


def test_a_variant_is_checked_by_the_module_nearest_its_leaves_and_at_its_initial_state():
    """`invalid_reason` without running anything: a gain rebuilds the controller, a dict
    entry or its element rebuilds the plant that holds the dict, the initial state is checked
    against the plant and a model of its own, and a leaf of the loop itself is set."""
    from robust_adp._axes import variants
    from robust_adp._variant_checks import invalid_reason, owner

    upright = plants.MechanicalState(q=jnp.array([0.0, 1.4]), dq=jnp.zeros(2))
    loop = dataclasses.replace(python_loop(initial=upright), model=cart(mc=-0.2))

    def reason(*axes):
        _, paths, values = variants(loop, list(axes))
        return [invalid_reason(loop, paths, row) for row in values]

    _, (path,), _ = variants(loop, [radp.Grid("plant.parameters.b.0", [0.1])])
    assert owner(loop, path) == (("plant",), ("parameters", "b"))
    assert reason(radp.Grid("controller.ks.1", [-1.0, 1.0]))[0].startswith(
        "controller.ks: must be positive"
    )
    assert reason(radp.Grid("plant.parameters.mc", [-1.0, 1.0])) == [
        refusal(-1.0, 0.3)
        .replace("[0.1, 0.2]", "[0. , 1.4]")
        .replace(
            f"{smallest_eigenvalue(-1.0, 0.3, 0.5, 0.2):.3g}",
            f"{smallest_eigenvalue(-1.0, 0.3, 0.5, 1.4):.3g}",
        ),
        "",
    ]
    # A scalar into the whole vector b: the plant is rebuilt with [x, x], which it accepts.
    assert reason(radp.Grid("plant.parameters.b", [0.3])) == [""]
    # The model (mc = -0.2) is positive definite where sin^2 q1 > 2/3 only.
    smallest = smallest_eigenvalue(-0.2, 0.3, 0.5, 0.0)
    assert reason(radp.Grid("initial.q.1", [0.0, 1.4])) == [
        f"model (EulerLagrangeSystem): M(q0): must be positive definite (smallest eigenvalue "
        f"{smallest:.3g}) at q0 = [0., 0.]",
        "",
    ]
    assert reason(radp.Grid("model.parameters.mp", [0.6])) == [""]  # sin^2(1.4) 0.6 > 0.2
    # The plant itself (its own model) indefinite at one initial state of the axis: an axis
    # of the initial state alone is checked against the plant too.
    indefinite = cart(mc=-0.2)
    own = dataclasses.replace(python_loop(initial=upright), plant=indefinite, model=indefinite)
    _, paths, values = variants(own, [radp.Grid("initial.q.1", [0.0, 1.4])])
    assert [invalid_reason(own, paths, row) for row in values] == [
        f"plant (EulerLagrangeSystem): M(q0): must be positive definite (smallest eigenvalue "
        f"{smallest:.3g}) at q0 = [0., 0.]",
        "",
    ]


def test_the_functions_are_checked_again_for_parameters_of_another_shape():
    """The abstract checks of a plant's functions are skipped for a plant of the same
    functions and parameter shapes (a sweep rebuilds one per variant), and run again for
    another shape."""
    cart()
    with pytest.raises(ValueError, match=r"^F: must return shape \(2,\), got \(2, 2\)"):
        cart(b=[[0.1, 0.0], [0.0, 0.05]])
