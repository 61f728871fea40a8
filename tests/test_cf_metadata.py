"""trajectory.nc as a CF dataset: every variable and coordinate with `units` and `long_name`,
signals of one meaning on one shared dimension (`joint`, `axis`, `weight`), the tracking
error's sign stated and checked against the variables it is computed from, the ideal weights
as a variable, and the provenance and the resolved config in the attributes.

One short arm run (0.05 s, the time-varying RISE loop, whose config extends the thesis's RISE
config) is shared by the module; the vessel runs under `slow`, a user's plant
that declares nothing in the fast suite.
"""

import importlib.metadata
import json
import tomllib

import equinox as eqx
import jax
import numpy as np
import pytest
import xarray as xr

from robust_adp.app._run import (
    ChannelLayout,
    _variable,
    run_config,
    trajectory_dataset,
    write_files,
)
from robust_adp.app.config import build_study, load_config
from robust_adp.app.observables import Dimension, Observable

from .conftest import CONFIGS

T1 = 0.05
PACKAGES = ("robust-adp", "jax", "jaxlib", "diffrax", "equinox", "optax", "numpy")
USER_CONFIG = f"""
extends = "{CONFIGS / "arm_rise.toml"}"
[plant]
kind = "euler_lagrange"
dimension = 2
M = "tests._user_plants:arm_mass_matrix"
G = "tests._user_plants:arm_gravity"
parameters = {{ zeta = [5.0, 1.0, 1.0, 1.2, 9.81] }}
"""


def _dataset(config):
    run = run_config(load_config(config, [f"sim.t1={T1}"]))
    assert run.metrics["status"] == "ok"
    return run, trajectory_dataset(run)


@pytest.fixture(scope="module")
def arm():
    return _dataset(CONFIGS / "arm_tv_rise.toml")


def _undescribed(dataset: xr.Dataset) -> list[str]:
    """The variables and coordinates of `dataset` without a non-empty `units` or
    `long_name`."""
    return [
        name
        for name, variable in dataset.variables.items()
        if not (variable.attrs.get("units") and variable.attrs.get("long_name"))
    ]


def _round_trip(dataset: xr.Dataset, path) -> xr.Dataset:
    dataset.to_netcdf(path, engine="h5netcdf")
    with xr.open_dataset(path, engine="h5netcdf") as saved:
        return saved.load()


# --- The layout rule, without simulating ------------------------------------------------------

JOINT = Dimension("joint", "joint", ("q1", "q2"))


def _layout(*variables):
    """The dims of each `(name, observable, shape)` laid out in turn on `time`."""
    layout = ChannelLayout()
    dims = [
        _variable(name, ["time"], np.zeros((4, *shape)), observable, layout)[0]
        for name, observable, shape in variables
    ]
    return dims, layout.coords


def test_signals_declaring_one_dimension_share_it_and_its_labels():
    dims, coords = _layout(
        ("q", Observable("angle", "rad", "q", dimension=JOINT), (2,)),
        ("tau", Observable("torque", "N m", "tau", dimension=JOINT), (2,)),
    )
    assert dims == [["time", "joint"], ["time", "joint"]]
    assert coords["joint"][1] == ["q1", "q2"]
    assert coords["joint"][2] == {"long_name": "joint", "units": "1"}


@pytest.mark.parametrize(
    "other, shape",
    [
        (JOINT, (3,)),  # another size
        (JOINT._replace(labels=("a", "b")), (2,)),  # other labels
    ],
)
def test_a_signal_that_disagrees_with_its_dimension_gets_its_own(other, shape):
    dims, coords = _layout(
        ("q", Observable("angle", "rad", "q", dimension=JOINT), (2,)),
        ("z", Observable("other", "rad", "z", dimension=other), shape),
    )
    assert dims == [["time", "joint"], ["time", "z_dim1"]]
    assert coords["joint"][1] == ["q1", "q2"]
    assert coords["z_dim1"][1] == [f"z{k + 1}" for k in range(shape[0])]
    assert coords["z_dim1"][2]["units"] == "1" and coords["z_dim1"][2]["long_name"]


def test_a_matrix_on_a_dimension_gets_its_column_dimension():
    weights = Dimension("weight", "weight", "W")
    dims, coords = _layout(("lam", Observable("covariance", "1", "W", dimension=weights), (3, 3)))
    assert dims == [["time", "weight", "weight_column"]]
    assert coords["weight"][1] == coords["weight_column"][1] == ["W1", "W2", "W3"]


def test_a_signal_declaring_no_units_still_gets_units_and_a_long_name():
    layout = ChannelLayout()
    _, _, attrs = _variable("x", ["time"], np.zeros((4, 2)), Observable("x"), layout)
    assert attrs["units"] == "unknown" and attrs["long_name"] == "x"
    _, _, attrs = _variable(
        "y", ["time"], np.zeros((4, 2)), Observable("y", ("m", None), "y"), layout
    )
    assert attrs["units"] == "m, unknown"
    assert layout.coords["y_units"][1] == ["m", "unknown"]
    assert layout.coords["y_units"][2]["units"] == "1"
    # A signal without channels (the regulator's empty reference state):
    _, _, attrs = _variable("z", ["time"], np.zeros((4, 0)), Observable("z", "m"), layout)
    assert attrs["units"] == "unknown" and "z_units" not in layout.coords


# --- The arm's trajectory ---------------------------------------------------------------------


def test_every_variable_and_coordinate_has_units_and_a_long_name(arm, tmp_path):
    _, dataset = arm
    assert _undescribed(dataset) == []
    assert _undescribed(_round_trip(dataset, tmp_path / "trajectory.nc")) == []
    assert dataset["time"].attrs["units"] == "s"
    assert dataset["joint"].attrs["units"] == "1"


def test_joint_signals_align_and_the_error_is_the_reference_minus_the_angle(arm):
    _, dataset = arm
    difference = dataset["signals.reference_position"] - dataset["state.plant.q"]
    assert difference.dims == ("time", "joint")
    assert list(dataset["joint"].values) == ["q1", "q2"]
    error = dataset["signals.tracking_error"]
    assert error.attrs["sign_convention"].startswith("e1 = q_ref - q")
    # Not the sign the attribute would state for `q - q_ref`:
    assert np.abs(difference).max() > 1e-3
    np.testing.assert_allclose(difference.transpose(*error.dims), error, rtol=0, atol=1e-12)
    for name in ("state.plant.dq", "signals.plant_input", "signals.robust_term"):
        assert dataset[name].dims[1] == "joint", name
    for name in ("sample.tracking_error", "sample.plant_input"):
        assert dataset[name].dims == ("sample_time", "joint"), name


def test_the_metric_samples_align_with_the_signals_they_sample(arm):
    """The output grid (`output_dt`) is every tenth sample (`sample_dt`): there the samples and
    the signals are the same values, on the same dimension and labels."""
    _, dataset = arm
    for signal, sample in [
        ("signals.tracking_error", "sample.tracking_error"),
        ("signals.plant_input", "sample.plant_input"),
    ]:
        samples = dataset[sample].sel(sample_time=dataset["time"].values, method="nearest")
        samples = samples.rename(sample_time="time").assign_coords(time=dataset["time"])
        assert samples.dims == dataset[signal].dims, sample
        difference = samples - dataset[signal]  # aligned by label, not broadcast
        assert difference.dims == dataset[signal].dims
        np.testing.assert_allclose(difference, 0.0, atol=1e-9)


def test_the_declaration_types_are_public_in_the_application():
    import robust_adp.app

    assert (robust_adp.app.Dimension, robust_adp.app.Observable) == (Dimension, Observable)


def test_the_ideal_weights_are_a_variable_on_the_weight_dimension(arm):
    _, dataset = arm
    with open(CONFIGS / "arm_rise.toml", "rb") as f:  # arm_tv_rise inherits them
        ideal = tomllib.load(f)["metrics"]["ideal_weights"]
    np.testing.assert_array_equal(dataset["ideal_weights"].values, ideal)
    error = dataset["state.learner.critic_weights"] - dataset["ideal_weights"]
    assert error.dims == ("time", "weight")
    assert dataset["state.learner.covariance"].dims == ("time", "weight", "weight_column")


def test_the_attributes_hold_the_conventions_the_resolved_config_and_the_provenance(arm):
    _, dataset = arm
    assert dataset.attrs["Conventions"] == "CF-1.10"
    config = json.loads(dataset.attrs["config"])
    with open(CONFIGS / "arm_rise.toml", "rb") as f:
        parent = tomllib.load(f)
    assert config["sim"]["t1"] == T1  # the --set override
    assert config["plant"] == parent["plant"]  # from the config arm_tv_rise extends
    assert "extends" not in config
    for package in PACKAGES:
        key = f"provenance_{package.replace('-', '_')}_version"
        assert dataset.attrs[key] == importlib.metadata.version(package), key
    assert dataset.attrs["provenance_device_kind"]


def _without_none(value):
    if isinstance(value, dict):
        return {k: _without_none(v) for k, v in value.items() if v is not None}
    return value


def test_the_resolved_config_fills_in_the_defaults_and_builds_the_same_study(arm):
    run, dataset = arm
    given, resolved = (
        json.loads(dataset.attrs["config"]),
        json.loads(dataset.attrs["resolved_config"]),
    )
    # Defaults the config files leave out (SimulationSettings and ClosedLoop's documented ones):
    assert "max_events" not in given["sim"] and resolved["sim"]["max_events"] == 256
    assert "observer" not in given and resolved["observer"] == {"kind": "none"}
    assert resolved["sim"]["t1"] == T1  # the --set override
    assert resolved["controller"]["ks0"] == given["controller"]["ks0"]
    # Nothing is made up: a study built from it (TOML has no null: those keys left out) is
    # the one the run simulated.
    study = build_study(_without_none(resolved))
    assert study.sim == run.config.sim
    same = jax.tree.map(
        lambda a, b: bool(np.array_equal(a, b)),
        eqx.filter(study.loop, eqx.is_array),
        eqx.filter(run.config.loop, eqx.is_array),
    )
    assert all(jax.tree.leaves(same))
    assert eqx.tree_equal(
        eqx.filter(study.loop, eqx.is_array, inverse=True),
        eqx.filter(run.config.loop, eqx.is_array, inverse=True),
    )


def test_the_attributes_survive_a_netcdf_round_trip(arm, tmp_path):
    _, dataset = arm
    saved = _round_trip(dataset, tmp_path / "trajectory.nc")
    assert saved.attrs == dataset.attrs
    for name, variable in dataset.variables.items():
        attrs = dict(saved[name].attrs)
        labels = variable.attrs.get("channel_labels")
        if labels is not None and len(labels) == 1:  # netCDF gives one string back alone
            attrs["channel_labels"] = [attrs["channel_labels"]]
        assert attrs == variable.attrs, name
        assert saved[name].dims == variable.dims, name


def test_metrics_json_and_the_trajectory_record_the_provenance(arm, tmp_path):
    run, _ = arm
    write_files(run, tmp_path, figures=False)
    record = json.loads((tmp_path / "metrics.json").read_text())["provenance"]
    for package in PACKAGES:
        assert record["versions"][package] == importlib.metadata.version(package)
    assert record["seeds"] == {}  # a run draws nothing at random
    with xr.open_dataset(tmp_path / "trajectory.nc", engine="h5netcdf") as saved:
        assert saved.attrs["provenance_numpy_version"] == importlib.metadata.version("numpy")


# --- The vessel and a user's plant ------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.ci
def test_the_vessels_pose_signals_share_axis_and_the_error_is_the_pose_minus_the_reference():
    _, dataset = _dataset(CONFIGS / "vessel_ndo.toml")
    assert _undescribed(dataset) == []
    assert list(dataset["axis"].values) == ["x", "y", "psi"]
    difference = dataset["state.plant.eta"] - dataset["signals.reference_position"]
    assert difference.dims == ("time", "axis")
    error = dataset["signals.tracking_error"]
    assert error.attrs["sign_convention"].startswith("e_eta = eta - eta_d")
    np.testing.assert_allclose(difference.transpose(*error.dims), error, rtol=0, atol=1e-12)
    for name in ("state.plant.nu", "signals.plant_input", "signals.disturbance_estimate"):
        assert dataset[name].dims == ("time", "axis"), name
    assert list(dataset["state.plant.eta_units"].values) == ["m", "m", "rad"]


def test_a_user_plant_that_declares_nothing_gets_joint_units_and_long_names(tmp_path):
    path = tmp_path / "user.toml"
    path.write_text(USER_CONFIG)
    _, dataset = _dataset(path)
    assert _undescribed(dataset) == []
    assert _undescribed(_round_trip(dataset, tmp_path / "trajectory.nc")) == []
    assert dataset["state.plant.q"].attrs["units"] == "unknown"
    assert list(dataset["joint"].values) == ["q1", "q2"]
    difference = dataset["signals.reference_position"] - dataset["state.plant.q"]
    assert difference.dims == ("time", "joint")
    np.testing.assert_allclose(difference, dataset["signals.tracking_error"], rtol=0, atol=1e-12)
