"""The examples in examples/: each runs end to end at a short horizon from the commands the
README gives, and what each claims holds (the regulator's closed-form value, the LQR
baseline's stability, the three-link arm's tracking)."""

import json
import re
import sys
import tomllib

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import tomli_w
from click.testing import CliRunner

from robust_adp.app.cli import main
from robust_adp.app.config import load_config

from .conftest import ROOT

EXAMPLES = ROOT / "examples"
T1 = 0.5


def invoke(args):
    # Hermetic, as in test_cli.py: no persistent compilation or export cache.
    return CliRunner().invoke(main, [str(a) for a in args], env={"ROBUST_ADP_CACHE": ""})


def succeeded(result):
    assert result.exception is None or isinstance(result.exception, SystemExit), result.exc_info
    assert result.exit_code == 0, result.output


# ----------------------------------------------------------------------------------------
# The regulator: V* = 2 x1^2 + 2 x1 x2 + x2^2 by the converse-HJB construction.

IDEAL = np.array([2.0, 2.0, 1.0])  # V* = x'Px on [x1^2, x1 x2, x2^2], P = [[2, 1], [1, 1]]


def test_the_closed_form_value_solves_the_hjb():
    """At W = W* the Bellman error (the HJB residual under u = -1/2 R^-1 g' dV*/dx') is zero
    everywhere, and the actor's control is the closed-form u* = -sqrt(1 + x1^2)(x1 + x2)."""
    loop = load_config(EXAMPLES / "regulator.toml").loop
    x = np.random.default_rng(0).normal(scale=2.0, size=(20, 2))

    @eqx.filter_jit
    def bellman(loop, xs):
        def one(x):
            z = loop.reference.init()
            signals = loop.error_system(loop.model, x, loop.reference, z)
            w = jnp.asarray(IDEAL)
            delta, _, control, _ = loop.learner.bellman_error(signals, w, w)
            return delta, control

        return jax.vmap(one)(xs)

    delta, control = bellman(loop, jnp.asarray(x))
    scale = (1 + np.sum(x**2, axis=1)) ** 2
    assert np.all(np.abs(np.asarray(delta)) < 1e-11 * scale), delta
    expected = -np.sqrt(1 + x[:, 0] ** 2) * (x[:, 0] + x[:, 1])
    np.testing.assert_allclose(control[:, 0], expected, rtol=1e-12, atol=1e-12)


@eqx.filter_jit
def plant_rates(loop, xs):
    """The plant's rate x' in the whole loop at each state of `xs` (other states initial)."""
    y0 = loop.init()

    def rate(x):
        y = type(y0)(x, y0.reference, y0.controller, y0.learner, y0.observer)
        return loop.vector_field(0.0, y).plant

    return jax.vmap(rate)(xs), jax.jacfwd(rate)(jnp.zeros(2))


@eqx.filter_jit
def lqr_design(loop):
    controller = loop.controller
    a, b = controller.linearisation(loop.model, loop.initial)
    return a, b, controller.gain(loop.model, loop.initial)


def test_the_lqr_baseline_stabilises_the_origin():
    """The LQR of regulator_lqr.toml: the linearisation A = [[0, 1], [0, -1]], B = [0, 1]'
    has the Riccati solution P of V*, so K = B'P = [1, 1], and the closed loop's Jacobian at
    the origin is A - BK = [[0, 1], [-1, -2]] (eigenvalues -1, -1)."""
    loop = load_config(EXAMPLES / "regulator_lqr.toml").loop
    a, b, gain = lqr_design(loop)
    np.testing.assert_allclose(a, [[0.0, 1.0], [0.0, -1.0]], atol=1e-14)
    np.testing.assert_allclose(b, [[0.0], [1.0]], atol=1e-14)
    np.testing.assert_allclose(gain, [[1.0, 1.0]], rtol=1e-10)
    _, jacobian = plant_rates(loop, jnp.zeros((1, 2)))
    np.testing.assert_allclose(jacobian, [[0.0, 1.0], [-1.0, -2.0]], atol=1e-10)
    eigenvalues = np.linalg.eigvals(np.asarray(jacobian))
    assert eigenvalues.real.max() < -0.99, eigenvalues


def test_regulator_with_a_controller_is_the_config_loop():
    """`radp.regulator(..., controller=LQR)` in one call gives the loop of the config, whose
    rate is f(x) - g(x) K x."""
    import robust_adp as radp
    from robust_adp import controllers, learning

    study = load_config(EXAMPLES / "regulator_lqr.toml")
    regulator = sys.modules[study.loop.plant.drift.__module__]  # the plugin file
    loop = radp.regulator(
        regulator.drift,
        regulator.input_matrix,
        learning.NoLearner(),
        [1.0, 1.0],
        controller=controllers.LQR(Q=np.eye(2), R=np.eye(1), x_eq=[0.0, 0.0], u_eq=[0.0]),
    )
    x = np.random.default_rng(1).normal(size=(5, 2))
    ours, _ = plant_rates(loop, jnp.asarray(x))
    theirs, _ = plant_rates(study.loop, jnp.asarray(x))
    np.testing.assert_allclose(ours, theirs, rtol=1e-14, atol=1e-14)
    u = -(x[:, 0] + x[:, 1])  # u = -K x, K = [1, 1]
    expected = np.stack([x[:, 1], -x[:, 1] + 0.5 * x[:, 0] ** 2 * (x[:, 0] + x[:, 1])], axis=1)
    expected[:, 1] += np.sqrt(1 + x[:, 0] ** 2) * u
    np.testing.assert_allclose(ours, expected, rtol=1e-12, atol=1e-12)


@pytest.fixture(scope="module")
def compared(tmp_path_factory):
    """The README's command, 10 s of each (exploration on throughout)."""
    out = tmp_path_factory.mktemp("compare") / "regulator"
    configs = [EXAMPLES / "regulator.toml", EXAMPLES / "regulator_lqr.toml"]
    args = ["compare", *configs, "--set", "sim.t1=10.0", "--out", out]
    return invoke(args), out


def test_compare_prints_both_side_by_side(compared):
    result, out = compared
    succeeded(result)
    table = (out / "table.txt").read_text().strip()
    assert table in result.stdout
    lines = table.splitlines()
    assert lines[0].split() == ["regulator", "regulator_lqr"]
    cells = [re.split(r"\s{2,}", line.strip()) for line in lines[2:] if ":" not in line]
    rows = {name: values for name, *values in cells if name}
    assert rows["status"] == ["ok", "ok"]
    # The example's plant declares no units; the weights are dimensionless.
    rmse = json.loads((out / "table.json").read_text())[0]["rmse"]
    assert rows["RMSE (3.44) [units not declared]"][0] == f"{rmse:.5g}"
    assert rows["CE critic (3.46) [-]"][-1] == "-"  # no learner, no weight error
    assert rows["t1 [s]"] == ["10", "10"]
    for label in ("regulator", "regulator_lqr"):
        assert (out / label / "metrics.json").is_file()
        assert (out / label / "trajectory.nc").is_file()


def test_compare_draws_the_runs_overlaid(compared):
    """Beside table.json: the tracking error, the input and the weights of the runs that have
    them, one panel per channel, each run's line its own signal."""
    import xarray as xr

    from robust_adp.app._figures import overlay_figures

    _, out = compared
    names = ("tracking_error", "input", "critic_weights", "actor_weights")
    for name in names:
        assert (out / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    runs = ("regulator", "regulator_lqr")
    datasets = {
        run: xr.load_dataset(out / run / "trajectory.nc", engine="h5netcdf") for run in runs
    }
    figures = overlay_figures(datasets)
    assert sorted(figures) == sorted(names)
    for name, variable in (
        ("tracking_error", "signals.tracking_error"),
        ("input", "signals.plant_input"),
    ):
        panels = [ax for ax in figures[name].axes if ax.get_visible() and ax.get_lines()]
        for k, ax in enumerate(panels[: datasets[runs[0]][variable].shape[1]]):
            lines = {line.get_label(): line for line in ax.get_lines()}
            assert set(lines) == set(runs), name
            for run in runs:
                np.testing.assert_array_equal(
                    lines[run].get_ydata(), datasets[run][variable].values[:, k]
                )
    # Only the learning loop has weights; the ideal W* = [2, 2, 1] dashed in each panel.
    panels = [ax for ax in figures["critic_weights"].axes if ax.get_visible()][:3]
    for ax, ideal in zip(panels, IDEAL, strict=True):
        labels = [line.get_label() for line in ax.get_lines()]
        assert labels == ["regulator", "ideal"]
        assert ax.get_lines()[1].get_ydata()[0] == ideal


def test_the_lqr_run_records_its_gain_eigenvalues_and_linearisation(compared):
    """metrics.json of the LQR run: (A, B) equal to central differences of the example's own
    functions at the origin, K to SciPy's CARE solution of them, the closed-loop eigenvalues
    to those of A - B K (all in the left half-plane)."""
    import scipy.linalg

    result, out = compared
    record = json.loads((out / "regulator_lqr" / "metrics.json").read_text())["lqr"]
    regulator = sys.modules[
        load_config(EXAMPLES / "regulator_lqr.toml").loop.plant.drift.__module__
    ]
    h, columns = 1e-6, []
    for k in range(2):
        step = np.eye(2)[k] * h
        rate = lambda x: np.asarray(regulator.drift(jnp.asarray(x)))  # noqa: E731
        columns.append((rate(step) - rate(-step)) / (2 * h))
    a = np.stack(columns, axis=1)
    b = np.asarray(regulator.input_matrix(jnp.zeros(2)))
    np.testing.assert_allclose(record["A"], a, atol=1e-8)
    np.testing.assert_allclose(record["B"], b, atol=1e-12)
    q, r = np.eye(2), np.eye(1)
    p = scipy.linalg.solve_continuous_are(a, b, q, r)
    gain = np.linalg.solve(r, b.T @ p)
    np.testing.assert_allclose(record["K"], gain, rtol=1e-7)
    eigenvalues = np.asarray(record["closed_loop_eigenvalues"]["real"]) + 1j * np.asarray(
        record["closed_loop_eigenvalues"]["imag"]
    )
    # A - B K = [[0, 1], [-1, -2]] is a Jordan block (-1 twice), whose eigenvalues move as
    # the square root of a perturbation: compare their sum and product (trace, determinant).
    closed = a - b @ gain
    assert eigenvalues.sum() == pytest.approx(np.trace(closed), abs=1e-7)
    assert eigenvalues.prod() == pytest.approx(np.linalg.det(closed), abs=1e-7)
    assert eigenvalues.real.max() < 0
    # ... and the compare run printed nothing of it (only `run` prints the summary).
    assert "LQR of the model" not in result.stdout


def test_the_learned_critic_converges_to_v_star(compared):
    """Measured: |W_c - W*| = 3.0e-4 after 10 s (1e-4 after the 30 s of the config)."""
    _, out = compared
    rows = {row["run"]: row for row in json.loads((out / "table.json").read_text())}
    metrics = json.loads((out / "regulator" / "metrics.json").read_text())
    assert metrics["status"] == "ok"
    np.testing.assert_allclose(metrics["final_critic_weights"], IDEAL, atol=3e-3)
    np.testing.assert_allclose(metrics["final_actor_weights"], IDEAL, atol=3e-3)
    assert rows["regulator"]["critic_weight_error"] < 3e-3
    assert "critic_weight_error" not in rows["regulator_lqr"]
    lqr = json.loads((out / "regulator_lqr" / "metrics.json").read_text())
    assert lqr["status"] == "ok"


# ----------------------------------------------------------------------------------------
# The three-link arm.


def closed_form_mass_matrix(q, m, l):
    """The textbook inertia matrix of three uniform rods (centres at l/2, I = m l^2 / 12)."""
    (m1, m2, m3), (l1, l2, l3) = m, l
    r1, r2, r3 = l1 / 2, l2 / 2, l3 / 2
    i1, i2, i3 = m1 * l1**2 / 12, m2 * l2**2 / 12, m3 * l3**2 / 12
    c2, c3, c23 = np.cos(q[1]), np.cos(q[2]), np.cos(q[1] + q[2])
    m11 = (
        i1 + i2 + i3 + m1 * r1**2 + m2 * (l1**2 + r2**2 + 2 * l1 * r2 * c2)
        + m3 * (l1**2 + l2**2 + r3**2 + 2 * l1 * l2 * c2 + 2 * l1 * r3 * c23 + 2 * l2 * r3 * c3)
    )  # fmt: skip
    m12 = (
        i2 + i3 + m2 * (r2**2 + l1 * r2 * c2)
        + m3 * (l2**2 + r3**2 + l1 * l2 * c2 + l1 * r3 * c23 + 2 * l2 * r3 * c3)
    )  # fmt: skip
    m13 = i3 + m3 * (r3**2 + l1 * r3 * c23 + l2 * r3 * c3)
    m22 = i2 + i3 + m2 * r2**2 + m3 * (l2**2 + r3**2 + 2 * l2 * r3 * c3)
    m23 = i3 + m3 * (r3**2 + l2 * r3 * c3)
    m33 = i3 + m3 * r3**2
    return np.array([[m11, m12, m13], [m12, m22, m23], [m13, m23, m33]])


def test_the_arm_plant_is_the_textbook_three_link_arm():
    """M from the centre-of-mass Jacobians equals the closed form; G is the gradient of the
    potential, checked at the pose where every link is horizontal."""
    plant = load_config(EXAMPLES / "three_link_arm.toml").loop.plant
    m, l = np.asarray(plant.parameters["m"]), np.asarray(plant.parameters["l"])
    qs = np.random.default_rng(2).uniform(-np.pi, np.pi, size=(10, 3))
    ours = eqx.filter_jit(lambda plant, qs: jax.vmap(plant.mass_matrix)(qs))(plant, qs)
    for q, matrix in zip(qs, np.asarray(ours), strict=True):
        np.testing.assert_allclose(matrix, closed_form_mass_matrix(q, m, l), rtol=1e-13, atol=1e-14)
    # All links horizontal: the torque at joint k holds every link beyond it.
    arms = np.array([m[0] * l[0] / 2 + (m[1] + m[2]) * l[0],
                     m[1] * l[1] / 2 + m[2] * l[1], m[2] * l[2] / 2])  # fmt: skip
    expected = 9.81 * np.cumsum(arms[::-1])[::-1]
    np.testing.assert_allclose(plant.gravity(jnp.zeros(3)), expected, rtol=1e-13)


ARM_T1 = 3.0


@pytest.fixture(scope="module")
def arm_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("arm") / "run"
    args = ["run", EXAMPLES / "three_link_arm.toml", "--set", f"sim.t1={ARM_T1}"]
    return invoke([*args, "--out", out, "--no-figures", "--quiet"]), out


def test_the_arm_tracks(arm_run):
    """Measured at the config's gains (ks0 = 100): RMSE 0.344 over 0-3 s, the start-up
    transient from rest (|e1(0)| = 1.3 rad), and 0.0075 over 1.5-3 s."""
    result, out = arm_run
    succeeded(result)
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["status"] == "ok"
    assert metrics["rmse"] < 0.45
    assert metrics["units"] == {"rmse": "rad", "energy": "N m"}  # revolute joints, as declared
    # A plugin config is traced in the run: nested traces inside the solve's count once.
    assert 0 < metrics["compile_time_s"] <= metrics["wall_time_s"]
    assert metrics["simulate_time_s"] >= 0
    import xarray as xr

    with xr.open_dataset(out / "trajectory.nc", engine="h5netcdf") as data:
        ts = data["sample_time"].values
        error = data["sample.tracking_error"].values[ts >= 1.5]
    assert np.sqrt(np.mean(np.sum(error**2, axis=1))) < 0.02


@pytest.mark.slow
@pytest.mark.ci
def test_the_arm_sweep_spec_runs(tmp_path):
    """The sweep spec, cut to four values of its axis and 0.5 s. (Two variants would cost more:
    on two devices a device's single variant runs on its own steps, whose compile is longer.)"""
    spec = tomllib.loads((EXAMPLES / "three_link_arm_sweep.toml").read_text())
    (axis,) = spec["axis"]
    assert axis["path"] == "controller.ks0"
    spec["base"] = str(EXAMPLES / spec["base"])
    spec["axis"] = [
        {"path": axis["path"], "name": axis["name"], "values": [50.0, 100.0, 200.0, 300.0]}
    ]
    short = tmp_path / "sweep.toml"
    short.write_text(tomli_w.dumps(spec))
    result = invoke(["sweep", short, "--out", tmp_path / "out", "--set", f"sim.t1={T1}"])
    succeeded(result)
    assert "4 variants: ok 4" in result.stdout


@pytest.mark.slow
@pytest.mark.ci
def test_the_arm_tune_spec_runs(tmp_path):
    """The tuning spec, one iteration of 0.5 s (compiling the reverse-mode gradient of the
    arm's loop takes most of it), on its adaptive steps: its first gradient agrees with
    central differences there, and the run says nothing about it."""
    result = invoke(
        [
            "tune",
            EXAMPLES / "three_link_arm_tune.toml",
            "--out",
            tmp_path / "tune",
            "--set",
            f"sim.t1={T1}",
            "--iterations",
            "1",
        ]
    )
    succeeded(result)
    outcome = json.loads((tmp_path / "tune" / "result.json").read_text())
    assert (tmp_path / "tune" / "tuned.toml").is_file()
    assert outcome["status"] == "iterations", outcome["status"]  # the budget was spent
    assert np.isfinite(outcome["best_loss"])
    assert outcome["gradient"] == "reverse" and outcome["gradient_check"]["agrees"]
    assert "gradient check" not in result.output


# ----------------------------------------------------------------------------------------
# The notebook.


@pytest.mark.slow
@pytest.mark.ci
def test_the_notebook_executes(monkeypatch):
    """examples/regulator.ipynb builds the regulator in Python, runs it, sweeps kc and plots;
    at a 0.5 s horizon (ROBUST_ADP_EXAMPLE_T1), in a fresh kernel."""
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    monkeypatch.setenv("ROBUST_ADP_EXAMPLE_T1", str(T1))
    monkeypatch.setenv("ROBUST_ADP_CACHE", "")
    notebook = nbformat.read(EXAMPLES / "regulator.ipynb", as_version=4)
    client = nbclient.NotebookClient(
        notebook,
        timeout=300,
        kernel_name="python3",
        resources={"metadata": {"path": str(EXAMPLES)}},
    )
    client.execute()
    text = "".join(
        output.get("text", "")
        for cell in notebook.cells
        if cell.cell_type == "code"
        for output in cell.outputs
    )
    assert "learned  ok True" in text and "lqr      ok True" in text
    assert not any(
        output.output_type == "error"
        for cell in notebook.cells
        if cell.cell_type == "code"
        for output in cell.outputs
    )


# ----------------------------------------------------------------------------------------
# compare's refusals: each one line and exit status 2, before anything is simulated.


def test_compare_names_runs_by_their_config_stems():
    from robust_adp.app._compare import labels

    assert labels(["a/x.toml", "b/x.toml", "y.toml", "c/x.toml"]) == ["x", "x_2", "y", "x_3"]


@pytest.mark.parametrize(
    "case",
    [
        "missing config",
        "bad --set",
        "--out under a file",
        "--out holds other files",
        "--out locked",
    ],
)
def test_compare_refuses_bad_inputs(tmp_path, case):
    from robust_adp.app._atomic import OutputLock

    configs = [EXAMPLES / "regulator.toml", EXAMPLES / "regulator_lqr.toml"]
    out = tmp_path / "out"
    extra, expected = [], ""
    lock = None
    if case == "missing config":
        configs.append(tmp_path / "absent.toml")
        expected = "absent.toml: no such config file"
    elif case == "bad --set":
        extra, expected = ["--set", "learner.kc=-1"], "learner.kc: must be positive"
    elif case == "--out under a file":
        (tmp_path / "file").write_text("")
        out = tmp_path / "file" / "out"
        expected = "is not a directory"
    elif case == "--out holds other files":
        out.mkdir()
        (out / "notes.txt").write_text("keep me")
        expected = "holds notes.txt, which compare does not write"
    else:
        lock = OutputLock(out).acquire()
        expected = "another robust-adp process is writing it"
    try:
        result = invoke(["compare", *configs, "--out", out, *extra])
    finally:
        if lock is not None:
            lock.release()
    assert result.exit_code == 2, result.output
    assert result.stdout == ""
    (line,) = result.stderr.splitlines()
    assert line.startswith("error: ") and expected in line, line
    assert not (out / "table.txt").exists()
    if case == "--out holds other files":
        assert (out / "notes.txt").read_text() == "keep me"
