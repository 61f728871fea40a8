"""Figures and trajectory files that know the system: what the components declare (names,
units, channel labels) labels the variables of trajectory.nc and every axis of the figures.

Three short runs (0.3 s) are shared by the module: the thesis's arm under RISE, the arm
under PD (through the command line, with svg figures) and a user's Euler-Lagrange plant with
its own labels and units under the thesis's loop.
"""

import dataclasses
import io
import json

import matplotlib
import numpy as np
import pytest
import xarray as xr
from click.testing import CliRunner
from matplotlib.colors import to_hex
from matplotlib.ticker import ScalarFormatter

from robust_adp.app._figures import run_figures, save, subplots
from robust_adp.app._run import observables, run_config, trajectory_dataset
from robust_adp.app.cli import main
from robust_adp.app.config import load_config
from robust_adp.app.observables import Observable, mechanical_observables, plant_observables
from robust_adp.plants import EulerLagrangeSystem

from ._user_plants import arm_gravity, arm_mass_matrix
from .conftest import CONFIGS
from .test_outputs import fake_results

matplotlib.use("Agg")

T1 = 0.3
USER_CONFIG = f"""
extends = "{CONFIGS / "arm_rise.toml"}"
description = "a user's arm with a revolute and a prismatic joint, as labelled"

[plant]
kind = "euler_lagrange"
dimension = 2
M = "tests._user_plants:arm_mass_matrix"
G = "tests._user_plants:arm_gravity"
parameters = {{ zeta = [5.0, 1.0, 1.0, 1.2, 9.81] }}
labels = ["shoulder", "slider"]
units = ["rad", "m"]
"""


def _run(config, overrides=()):
    run = run_config(load_config(config, [f"sim.t1={T1}", *overrides]))
    assert run.metrics["status"] == "ok"
    dataset = trajectory_dataset(run)
    return dataset, run.metrics, run_figures(dataset, run.metrics)


@pytest.fixture(scope="module")
def arm():
    return _run(CONFIGS / "arm_rise.toml")


@pytest.fixture(scope="module")
def user(tmp_path_factory):
    path = tmp_path_factory.mktemp("user") / "user_arm.toml"
    path.write_text(USER_CONFIG)
    return _run(path)


@pytest.fixture(scope="module")
def arm_pd_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("pd") / "run"
    args = ["run", str(CONFIGS / "arm_pd.toml"), "--set", f"sim.t1={T1}", "--quiet"]
    result = CliRunner().invoke(
        main, [*args, "--out", str(out), "--figure-format", "svg"], env={"ROBUST_ADP_CACHE": ""}
    )
    assert result.exit_code == 0, result.output
    return out


def _axes(figure):
    return [ax for ax in figure.axes if ax.get_visible()]


def _whole_run_ylabels(figure):
    """The y labels of the panels over the whole run (not the zoom panels after the
    transient), in channel order."""
    return [
        ax.get_ylabel() for ax in _axes(figure) if not ax.get_title(loc="left").startswith("after")
    ]


def _lines(figure):
    return [line for ax in _axes(figure) for line in ax.get_lines()]


def test_a_user_systems_figures_carry_its_labels_and_units(user):
    _, _, figures = user
    assert {"tracking", "errors", "input", "estimate", "critic_weights", "actor_weights"} <= set(
        figures
    )
    assert _whole_run_ylabels(figures["tracking"]) == ["shoulder [rad]", "slider [m]"]
    assert _whole_run_ylabels(figures["errors"]) == ["e_shoulder [rad]", "e_slider [m]"]
    # Generalised forces: a torque on the revolute joint, a force on the prismatic one.
    assert _whole_run_ylabels(figures["input"]) == ["tau1 [N m]", "tau2 [N]"]
    assert _whole_run_ylabels(figures["estimate"]) == ["f+d1 [N m]", "f+d2 [N]"]
    assert set(_whole_run_ylabels(figures["critic_weights"])) == {"critic weights Wc [-]"}


def test_a_user_systems_trajectory_carries_its_labels_and_units(user):
    dataset, _, _ = user
    q, dq = dataset["state.plant.q"], dataset["state.plant.dq"]
    assert q.dims == dq.dims == ("time", "joint")
    assert list(dataset["joint"].values) == ["shoulder", "slider"]
    assert list(dataset["state.plant.q_units"].values) == ["rad", "m"]
    assert dq.attrs["channel_labels"] == ["dshoulder", "dslider"]
    assert list(dataset["state.plant.dq_units"].values) == ["rad/s", "m/s"]
    assert dataset["signals.reference_position"].attrs["reference_of"] == "state.plant.q"


def test_a_user_plant_that_declares_nothing_gets_generic_labels():
    loop = load_config(CONFIGS / "arm_rise.toml").loop
    plant = EulerLagrangeSystem(
        2, arm_mass_matrix, parameters={"zeta": [5.0, 1.0, 1.0, 1.2, 9.81]}, G=arm_gravity
    )
    declared = observables(dataclasses.replace(loop, plant=plant, model=plant))
    q = declared["state.plant.q"]
    assert (q.channel_labels(2), q.channel_units(2)) == (("q1", "q2"), (None, None))
    assert declared["signals.plant_input"].channel_labels(2) == ("tau1", "tau2")
    # The rest of the loop still declares its own: the thesis basis (3.38) names its terms
    # from the labels of X, here the generic coordinates'.
    assert declared["state.learner.critic_weights"].channel_labels(8)[:5] == (
        "e_q1^2", "e_q1 e_q2", "e_q2^2", "s_q1^2", "s_q1^2 cos q2"
    )  # fmt: skip


class _LabelledArm(EulerLagrangeSystem):
    """A user plant class that declares its own signals (`plant_observables.register`)."""


@plant_observables.register
def _(plant: _LabelledArm):
    return mechanical_observables(Observable("link angle", ("rad", "m"), ("base", "arm")))


def test_a_user_class_registered_for_its_observables_labels_the_trajectory():
    loop = load_config(CONFIGS / "arm_rise.toml").loop
    plant = _LabelledArm(
        2, arm_mass_matrix, parameters={"zeta": [5.0, 1.0, 1.0, 1.2, 9.81]}, G=arm_gravity
    )
    declared = observables(dataclasses.replace(loop, plant=plant, model=plant))
    q = declared["state.plant.q"]
    assert (q.long_name, q.channel_labels(2), q.channel_units(2)) == (
        "link angle", ("base", "arm"), ("rad", "m")
    )  # fmt: skip
    assert declared["signals.plant_input"].channel_units(2) == ("N m", "N")
    # The error system derives its signals from the plant's: e1 = q_ref - q on the same labels.
    assert declared["signals.tracking_error"].channel_labels(2) == ("e_base", "e_arm")
    # An unregistered sibling class still gets the generic coordinates.
    generic = EulerLagrangeSystem(2, arm_mass_matrix, parameters={"zeta": np.ones(5)})
    assert plant_observables(generic)["state.q"].channel_labels(2) == ("q1", "q2")


def test_user_labels_of_the_wrong_length_are_refused():
    with pytest.raises(ValueError, match=r"labels: must have 2 entries \(one per coordinate\)"):
        EulerLagrangeSystem(2, arm_mass_matrix, parameters={"zeta": np.ones(5)}, labels=["a"])


def test_every_axis_of_the_arms_figures_has_labels_with_units(arm):
    _, _, figures = arm
    assert {"tracking", "errors", "estimate", "critic_weights", "actor_weights"} <= set(figures)
    for name, figure in figures.items():
        for ax in _axes(figure):
            assert ax.get_xlabel(), name
            assert ax.get_ylabel().endswith("]"), (name, ax.get_ylabel())
    assert _whole_run_ylabels(figures["tracking"]) == ["q1 [rad]", "q2 [rad]"]
    assert _whole_run_ylabels(figures["errors"]) == ["e_q1 [rad]", "e_q2 [rad]"]
    assert _whole_run_ylabels(figures["input"]) == ["tau1 [N m]", "tau2 [N m]"]


def test_the_ideal_weights_are_dashed_in_their_weights_colour_and_labelled(arm):
    _, metrics, figures = arm
    ideal = metrics["ideal_weights"]
    lines = {line.get_label(): line for line in _axes(figures["critic_weights"])[0].get_lines()}
    # Each weight's line is labelled by the term of the thesis basis (3.38) it multiplies.
    labels = metrics["weight_labels"]
    assert labels[3:5] == ["s_q1^2", "s_q1^2 cos q2"]
    for label, value in zip(labels, ideal, strict=True):
        curve, target = lines[label], lines[f"{label} ideal"]
        assert target.get_linestyle() == "--" and curve.get_linestyle() != "--"
        assert to_hex(target.get_color()) == to_hex(curve.get_color())
        np.testing.assert_allclose(target.get_ydata(), value)


def _weights_dataset(n: int, offset: float = 0.0) -> xr.Dataset:
    """A dataset with the variables a run's figures need and `n` critic weights."""
    t = np.linspace(0.0, 1.0, 11)
    weights = offset + 1e-4 * np.sin(np.outer(t, np.arange(1, n + 1)))
    return xr.Dataset(
        {
            "signals.tracking_error": (("time", "e"), np.zeros((11, 1)), {"units": "rad"}),
            "signals.plant_input": (("time", "u"), np.zeros((11, 1)), {"units": "N m"}),
            "sample.tracking_error": (("sample_time", "e"), np.ones((11, 1))),
            "state.learner.critic_weights": (
                ("time", "w"),
                weights,
                {"long_name": "critic weights Wc", "units": "1"},
            ),
        },
        coords={
            "time": t,
            "sample_time": t,
            "e": ["e1"],
            "u": ["u1"],
            "w": [f"W{k + 1}" for k in range(n)],
        },
    )


def test_twelve_weights_get_twelve_distinct_colour_and_line_style_pairs():
    metrics = {"rmse": 1.0, "ideal_weights": list(np.linspace(-1, 1, 12))}
    figure = run_figures(_weights_dataset(12), metrics)["critic_weights"]
    curves = [line for line in _axes(figure)[0].get_lines() if "ideal" not in line.get_label()]
    assert [line.get_label() for line in curves] == [f"W{k + 1}" for k in range(12)]
    styles = {(to_hex(line.get_color()), line.get_linestyle()) for line in curves}
    assert len(styles) == 12
    assert "--" not in {style for _, style in styles}  # dashes are the ideal weights'


def test_tick_labels_are_plain_numbers():
    figure = run_figures(_weights_dataset(3, offset=1000.0), {"rmse": 1.0})["critic_weights"]
    figure.savefig(io.BytesIO(), format="png")
    ax = _axes(figure)[0]
    assert isinstance(ax.yaxis.get_major_formatter(), ScalarFormatter)
    assert ax.yaxis.get_offset_text().get_text() == ""
    ticks = [float(tick.get_text()) for tick in ax.get_yticklabels() if tick.get_text()]
    assert ticks and all(999 < tick < 1001 for tick in ticks)  # not 0.00002 + an offset


@pytest.mark.parametrize("suffix", ["png", "svg"])
def test_a_saved_figure_carries_the_provenance_it_is_given(tmp_path, suffix):
    from xml.etree import ElementTree

    from PIL import Image

    record = {"versions": {"robust-adp": "0.1.0"}, "seeds": {"scenarios.monte_carlo.seed": 7}}
    path = save(subplots(figsize=(2, 2))[0], tmp_path / f"f.{suffix}", provenance=record)
    if suffix == "png":  # a text chunk of its own
        with Image.open(path) as image:
            assert json.loads(image.text["provenance"]) == record
    else:  # the Dublin Core description, escaped as XML
        found = ElementTree.parse(path).find(".//{http://purl.org/dc/elements/1.1/}description")
        assert json.loads(found.text) == record
    with Image.open(save(subplots(figsize=(2, 2))[0], tmp_path / "g.png")) as image:
        assert "provenance" not in image.text


def test_the_transient_gets_a_zoom_panel_that_leaves_it_out():
    dataset = _weights_dataset(2)
    error = np.exp(-50 * dataset["time"].values)[:, None] * 100 + 1e-3
    dataset["signals.tracking_error"] = (("time", "e"), error, {"units": "rad"})
    figure = run_figures(dataset, {"rmse": 1.0})["errors"]
    whole, zoom = _axes(figure)
    assert zoom.get_title(loc="left").startswith("after t = 0.1 s")
    assert zoom.get_ylabel() == whole.get_ylabel() == "e1 [rad]"
    assert zoom.get_ylim()[1] < 1.0 < whole.get_ylim()[1]


def test_no_rise_estimate_line_without_a_rise_term(arm_pd_dir, arm):
    with xr.open_dataset(arm_pd_dir / "trajectory.nc", engine="h5netcdf") as dataset:
        dataset.load()
    metrics = json.loads((arm_pd_dir / "metrics.json").read_text())
    figures = run_figures(dataset, metrics)
    assert "estimate_of" not in dataset["signals.robust_term"].attrs
    assert "estimate" not in figures
    labels = [line.get_label() for figure in figures.values() for line in _lines(figure)]
    assert not [label for label in labels if "RISE" in label or "estimate" in label]
    # The RISE loop draws its estimate against the lumped uncertainty.
    estimate = [line.get_label() for line in _lines(arm[2]["estimate"])]
    assert "RISE estimate of f + d" in estimate and "true uncertainty f + d" in estimate


def test_trajectory_variables_carry_units_and_long_names(arm_pd_dir, arm):
    with xr.open_dataset(arm_pd_dir / "trajectory.nc", engine="h5netcdf") as saved:
        for dataset in (saved, arm[0]):
            for name, variable in dataset.data_vars.items():
                assert variable.attrs.get("units"), name
                assert variable.attrs.get("long_name"), name
            assert dataset["time"].attrs["units"] == "s"
        assert saved["state.plant.q"].attrs["units"] == "rad"
        assert saved["state.plant.dq"].attrs["units"] == "rad/s"
        assert saved["signals.plant_input"].attrs["units"] == "N m"
        assert saved["signals.plant_input"].attrs["channel_labels"] == ["tau1", "tau2"]
        assert list(saved["signals.plant_input"].coords["joint"].values) == ["q1", "q2"]
    assert arm[0]["signals.robust_term"].attrs["estimate_of"] == "signals.lumped_uncertainty"


def test_figure_format_svg_writes_svg_files(arm_pd_dir, tmp_path):
    figures = sorted(p.name for p in arm_pd_dir.iterdir() if p.suffix in (".png", ".svg", ".pdf"))
    assert figures and all(name.endswith(".svg") for name in figures), figures
    assert {"tracking.svg", "errors.svg", "input.svg"} <= set(figures)
    assert b"<svg" in (arm_pd_dir / "tracking.svg").read_bytes()[:2000]
    fake_results(tmp_path / "results.nc")  # a sweep over controller.ks: the dimension ks
    result = CliRunner().invoke(main, ["plot", str(tmp_path), "--figure-format", "svg"])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "curve_rmse_ks.svg").read_bytes()[:5] == b"<?xml"
    assert not list(tmp_path.glob("*.png"))


# --- Sweep figures --------------------------------------------------------------------------

# A sweep of the arm over a log-spaced gain and an initial angle (in rad), with four Monte
# Carlo draws of the critic gain at every grid point; its values are `fake_run_block`'s:
# the RMSE of variant `row` (C order over ks, q_0, sample) is `1 + row`.
FIGURE_SWEEP = f"""
name = "figures"
base = "{(CONFIGS / "arm_rise.toml").as_posix()}"
set = ["sim.t1=0.2"]
chunk_size = 8
[[axis]]
path = "controller.ks"
logspace = [2.0, 3.0, 3]
[[axis]]
path = "initial.q.0"
values = [0.1, 0.5]
[monte_carlo]
samples = 4
[[monte_carlo.param]]
path = "learner.kc"
uniform = [700.0, 900.0]
"""
KS, Q0, SAMPLES = np.logspace(2.0, 3.0, 3), [0.1, 0.5], 4


@pytest.fixture(scope="module")
def sweep_results(tmp_path_factory):
    from robust_adp.app.sweep._plot import read_results, sweep_figures

    from .test_outputs import fake_sweep_dir

    directory = fake_sweep_dir(tmp_path_factory.mktemp("sweep") / "swept", spec=FIGURE_SWEEP)
    dataset = read_results(directory)
    return dataset, sweep_figures(dataset)


def _texts(figure) -> list[str]:
    """Every text of a figure: titles, axis labels, legend entries and titles."""
    out = [t.get_text() for t in figure.texts]
    for ax in figure.axes:
        out += [ax.get_title(), ax.get_xlabel(), ax.get_ylabel()]
        legend = ax.get_legend()
        if legend is not None:
            out += [t.get_text() for t in legend.get_texts()] + [legend.get_title().get_text()]
    return [t for t in out if t]


def test_sweep_figures_label_their_axes_with_the_datasets_long_names_and_units(sweep_results):
    dataset, figures = sweep_results
    metrics = ("rmse", "energy", "critic_weight_error", "actor_weight_error")
    assert set(figures) == {
        *(f"curve_{key}_{axis}" for key in metrics for axis in ("ks", "q_0")),
        *(f"{kind}_{key}" for key in metrics for kind in ("heatmap", "histogram")),
    }
    rmse = dataset["rmse"].attrs["long_name"]
    # The arm's tracking error is in rad, its input in N m; the gain ks is a plain number.
    (ax,) = _axes(figures["curve_rmse_q_0"])
    assert ax.get_ylabel().replace("\n", " ") == f"{rmse} [rad]"
    assert ax.get_xlabel() == "swept value of initial.q.0 [rad]"
    (ax,) = _axes(figures["curve_energy_ks"])
    assert ax.get_ylabel().replace("\n", " ").endswith("[N m]")
    assert ax.get_xlabel() == "swept value of controller.ks [-]"
    heatmap, colorbar = _axes(figures["heatmap_rmse"])
    assert heatmap.get_xlabel() == "swept value of controller.ks [-]"
    assert heatmap.get_ylabel() == "swept value of initial.q.0 [rad]"
    assert colorbar.get_ylabel().replace("\n", " ") == f"median of 4 samples: {rmse} [rad]"
    for ax in _axes(figures["histogram_energy"]):
        assert ax.get_xlabel().replace("\n", " ").endswith("[N m]")


def test_a_logspace_axis_is_drawn_on_a_log_scale(sweep_results):
    from robust_adp.app.sweep._plot import log_spaced

    _, figures = sweep_results
    assert _axes(figures["curve_rmse_ks"])[0].get_xscale() == "log"
    assert _axes(figures["curve_rmse_q_0"])[0].get_xscale() == "linear"
    heatmap = _axes(figures["heatmap_rmse"])[0]
    assert (heatmap.get_xscale(), heatmap.get_yscale()) == ("log", "linear")
    assert log_spaced(np.logspace(-3, 2, 6)) and log_spaced(np.geomspace(2, 50, 4)[::-1])
    assert not log_spaced(np.linspace(1, 100, 5))
    assert not log_spaced([1.0, 10.0])  # two values are evenly spaced either way
    assert not log_spaced([1.0, 10.0, 200.0]) and not log_spaced(-np.logspace(0, 2, 3))


def test_a_single_bases_figures_have_no_internal_labels(sweep_results):
    _, figures = sweep_results
    for name, figure in figures.items():
        for text in _texts(figure):
            assert "base" not in text and "median)" not in text, (name, text)


def test_monte_carlo_samples_are_a_distribution_per_grid_point(sweep_results):
    """The curve's median at each grid point is that of its own four samples, and the
    histograms have one panel per grid point holding exactly its samples (no pooling)."""
    dataset, figures = sweep_results
    (ax,) = _axes(figures["curve_rmse_ks"])
    lines = [line for line in ax.get_lines() if len(line.get_xdata()) == len(KS)]
    assert len(lines) == len(Q0)  # one line per initial angle: the grid points are kept apart
    for j, line in enumerate(lines):
        np.testing.assert_allclose(line.get_xdata(), KS, rtol=1e-12)
        rows = [(i * len(Q0) + j) * SAMPLES + np.arange(SAMPLES) for i in range(len(KS))]
        np.testing.assert_allclose(line.get_ydata(), [np.median(1.0 + r) for r in rows])
    panels = _axes(figures["histogram_rmse"])
    assert len(panels) == len(KS) * len(Q0)
    for k, panel in enumerate(panels):
        heights = [patch.get_height() for patch in panel.patches]
        assert sum(heights) == SAMPLES
        edges = [patch.get_x() for patch in panel.patches if patch.get_height()]
        first = 1.0 + k * SAMPLES  # the panel's samples are rows k * 4 ... k * 4 + 3
        assert min(edges) <= first and max(edges) <= first + SAMPLES - 1
        assert min(edges) > first - 1.0


def test_labelled_bases_name_their_lines_and_nothing_else(tmp_path):
    from robust_adp.app.sweep._plot import read_results, sweep_figures

    from .test_outputs import fake_sweep_dir

    arm, tv = ((CONFIGS / f"arm_{name}.toml").as_posix() for name in ("rise", "tv_rise"))
    spec = f"""
name = "bases"
base = {{ rise = "{arm}", tv = "{tv}" }}
set = ["sim.t1=0.2"]
[[axis]]
path = "controller.beta"
values = [2.0, 5.0]
[monte_carlo]
samples = 4
[[monte_carlo.param]]
path = "learner.kc"
uniform = [700.0, 900.0]
"""
    figures = sweep_figures(read_results(fake_sweep_dir(tmp_path / "swept", spec=spec)))
    (ax,) = _axes(figures["curve_rmse_beta"])
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["rise", "tv"]
    title = "median and 10-90 % of 4 Monte Carlo samples per point"
    assert ax.get_legend().get_title().get_text() == title
    # A panel per value of beta, a histogram per base in each, labelled with its base.
    panels = _axes(figures["histogram_rmse"])
    assert [ax.get_title() for ax in panels] == ["beta = 2", "beta = 5"]
    for ax in panels:
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        assert labels == ["rise (n = 4)", "tv (n = 4)"]


# --- Units of the printed scalars -----------------------------------------------------------


def test_a_sum_over_channels_of_different_units_is_printed_as_mixed(user, arm):
    """The user's arm has a revolute and a prismatic joint: its RMSE sums rad and m, its
    energy N m and N. The result line says so, a note names the components of one unit, and
    the compare table, with the thesis's arm beside it, gives each cell its own unit."""
    from robust_adp.app._compare import _row, format_table
    from robust_adp.app._run_summary import notes, result_line

    _, metrics, _ = user
    assert metrics["units"]["rmse"] == "rad, m"
    assert metrics["units"]["energy"] == "N m, N"
    line = result_line(metrics)
    assert f"RMSE {metrics['rmse']:.5g} [mixed: rad, m]" in line
    assert f"E_T {metrics['energy']:.5g} [mixed: N m, N]" in line
    first, second = notes(metrics, None)[:2]
    assert first == (
        "the RMSE sums errors in rad and m; to take it over one unit, set "
        "metrics.error_components = [0] (rad) or [1] (m)"
    )
    assert second.startswith("E_T sums inputs in N m and N;")
    rows = [_row("user", "user.toml", "", metrics), _row("arm", "arm.toml", "", arm[1])]
    table = format_table(rows).splitlines()
    (rmse,) = [row for row in table if row.startswith("RMSE")]
    assert rmse.split()[:2] == ["RMSE", "(3.44)"]  # no unit in the label: the runs differ
    assert f"{metrics['rmse']:.5g} [mixed: rad, m]" in rmse
    assert f"{arm[1]['rmse']:.5g} [rad]" in rmse
    assert any(row.startswith("CE critic (3.46) [-]") for row in table)
    assert "note: user: the RMSE sums errors in rad and m;" in "\n".join(table)


def test_the_rmse_has_the_units_of_the_error_components_it_sums(tmp_path):
    from types import SimpleNamespace

    from robust_adp import MetricSettings
    from robust_adp.app._metric_units import metric_units

    path = tmp_path / "user_arm.toml"
    path.write_text(USER_CONFIG)
    loop = load_config(path).loop
    samples = SimpleNamespace(tracking_error=np.zeros((3, 2)), plant_input=np.zeros((3, 2)))
    for components, units in (((1,), "m"), ((0,), "rad"), (None, "rad, m"), ((1, 0), "m, rad")):
        settings = MetricSettings(error_components=components)
        assert metric_units(loop, settings, samples, ["rmse", "energy"]) == {
            "rmse": units,
            "energy": "N m, N",
        }


def test_a_sweep_figure_counts_invalid_variants_apart_from_failed_ones():
    """Variants the plant check refused are `invalid`, never simulated: the figures' note
    names them apart from the solves that failed, and says nothing when all are ok."""
    from robust_adp.app.sweep._plot import _failed_note

    def note(*status):
        return _failed_note(xr.Dataset({"status": ("variant", np.array(status))}))

    assert note("ok", "invalid", "invalid", "step_limit", "ok") == (
        "2 invalid and 1 failed of 5 variants (left out)"
    )
    assert note("ok", "invalid") == "1 invalid of 2 variants (left out)"
    assert note("non_finite", "ok", "ok") == "1 failed of 3 variants (left out)"
    assert note("ok", "ok") == ""
