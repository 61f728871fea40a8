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

from robust_adp._figures import run_figures, save, subplots
from robust_adp._run import observables, run_config, trajectory_dataset
from robust_adp.cli import main
from robust_adp.config import load_config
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
