"""The RMSE's definition options (`metrics.rmse_reduction`, `metrics.rmse_window`): closed forms
and NumPy written out here, the config checks, and a run's metrics.json recomputed from its
saved samples."""

import json

import jax.numpy as jnp
import numpy as np
import pytest
from click.testing import CliRunner

from robust_adp import MetricSettings, metrics
from robust_adp.app.cli import main
from robust_adp.app.config import ConfigError, load_config

RNG = np.random.default_rng(32)
ERROR = RNG.normal(size=(401, 3)) * np.array([0.5, 2.0, 0.1])


def _per_component(error):
    return np.array([np.mean(error[:, j] ** 2) for j in range(error.shape[1])])


@pytest.mark.parametrize(
    ("reduction", "expected"),
    [
        ("norm", lambda m: np.sqrt(m[0] + m[1] + m[2])),
        ("mean", lambda m: np.sqrt((m[0] + m[1] + m[2]) / 3)),
        ("sum", lambda m: np.sqrt(m[0]) + np.sqrt(m[1]) + np.sqrt(m[2])),
    ],
)
def test_each_reduction_against_numpy(reduction, expected):
    ours = float(metrics.rmse(jnp.asarray(ERROR), reduction=reduction))
    assert ours == pytest.approx(expected(_per_component(ERROR)), rel=1e-13)
    batch = np.stack([ERROR, 3 * ERROR])
    np.testing.assert_allclose(
        metrics.rmse(jnp.asarray(batch), reduction=reduction),
        [ours, 3 * ours],
        rtol=1e-13,
    )


def test_reductions_on_a_closed_form():
    """`e = [r cos t, r sin t]` has `|e| = r` at every sample: the norm RMSE is `r` and the
    per-component mean `r / sqrt(2)` over any window; the sum over one period sampled without
    its end point is `2 r / sqrt(2)` (each component's mean square is exactly `r^2 / 2`)."""
    r = 0.7
    ts = np.linspace(0.0, 2 * np.pi, 1001)
    error = jnp.asarray(r * np.stack([np.cos(ts), np.sin(ts)], axis=1))
    for window in (None, (0.3, 2.0), (1.0, 6.0)):
        mask = metrics.window_mask(jnp.asarray(ts), window)
        norm = float(metrics.rmse(error, mask=mask))
        assert norm == pytest.approx(r, rel=1e-13)
        mean = float(metrics.rmse(error, reduction="mean", mask=mask))
        assert mean == pytest.approx(r / np.sqrt(2), rel=1e-13)
    one_period = metrics.window_mask(jnp.asarray(ts), (0.0, ts[-2]))
    total = float(metrics.rmse(error, reduction="sum", mask=one_period))
    assert total == pytest.approx(2 * r / np.sqrt(2), rel=1e-12)


def test_the_window_keeps_the_samples_inside_it_ends_included():
    ts = np.round(np.arange(401) * 1e-3, 12)
    mask = np.asarray(metrics.window_mask(jnp.asarray(ts), (0.1, 0.25)))
    assert mask.sum() == 151 and mask[100] and mask[250] and not mask[99] and not mask[251]
    # An end a rounding error off a grid point keeps that point.
    assert (
        np.asarray(metrics.window_mask(jnp.asarray(ts), (0.1 + 1e-15, 0.25 - 1e-15))).sum() == 151
    )
    kept = ERROR[mask]
    for reduction, expected in [
        ("norm", np.sqrt(np.mean(np.sum(kept**2, axis=1)))),
        ("mean", np.sqrt(np.mean(kept**2))),
        ("sum", np.sum(np.sqrt(np.mean(kept**2, axis=0)))),
    ]:
        ours = metrics.rmse(jnp.asarray(ERROR), reduction=reduction, mask=jnp.asarray(mask))
        assert float(ours) == pytest.approx(expected, rel=1e-13), reduction


def test_trajectory_metrics_take_the_definition():
    class Samples:
        tracking_error = jnp.asarray(ERROR)
        plant_input = jnp.ones((401, 2))
        sample_ts = jnp.asarray(np.arange(401) * 1e-3)

        class final_state:
            learner = None
            observer = None

    out = metrics.trajectory_metrics(
        Samples, components=np.array([0, 1]), rmse_reduction="sum", rmse_window=(0.2, 0.4)
    )
    kept = ERROR[200:, :2]
    assert float(out["rmse"]) == pytest.approx(np.sum(np.sqrt(np.mean(kept**2, axis=0))))
    assert float(out["energy"]) == pytest.approx(802.0)  # every sample, whatever the window


def test_the_integral_forms_take_the_reduction():
    """From integrals of the squared error per component over a run of length `T`, each
    component's mean square is `I_j / T`, combined as each reduction says (written out here
    with NumPy), in `rmse_of_integral` and in `trajectory_metrics`; a window, which selects
    samples, is refused with integrals."""
    integral, duration = np.array([0.8, 3.2, 0.05]), 0.8
    m = integral / duration
    expected = {
        "norm": np.sqrt(np.sum(m)),
        "mean": np.sqrt(np.mean(m)),
        "sum": np.sum(np.sqrt(m)),
    }

    class Integrated:
        ts = jnp.asarray([0.5, 1.3])

        class integrals:
            squared_tracking_error = jnp.asarray(integral)
            absolute_plant_input = jnp.asarray([0.2, 0.3])

        class final_state:
            learner = None
            observer = None

    for reduction, value in expected.items():
        ours = metrics.rmse_of_integral(jnp.asarray(integral), duration, reduction=reduction)
        assert float(ours) == pytest.approx(value, rel=1e-13), reduction
        out = metrics.trajectory_metrics(Integrated, rmse_reduction=reduction, sample_dt=1e-3)
        assert float(out["rmse"]) == pytest.approx(value, rel=1e-13), reduction
        assert float(out["energy"]) == pytest.approx(500.0)
    with pytest.raises(ValueError, match="rmse_window"):
        metrics.trajectory_metrics(Integrated, rmse_window=(0.6, 1.0), sample_dt=1e-3)
    with pytest.raises(ValueError, match="rmse_window: needs the samples"):
        MetricSettings(integrals=True, rmse_window=(0.0, 1.0))


@pytest.mark.parametrize(
    ("settings", "message"),
    [
        (dict(rmse_reduction="median"), "rmse_reduction: must be one of"),
        (dict(rmse_window=(1.0,)), r"rmse_window: must be \[start, stop\]"),
        (dict(rmse_window=(2.0, 1.0)), "start < stop"),
        (dict(rmse_window=(0.0, float("inf"))), "two finite numbers"),
        (dict(rmse_window=(True, 2.0)), "rmse_window"),
    ],
)
def test_bad_definitions_are_refused(settings, message):
    with pytest.raises(ValueError, match=message):
        MetricSettings(**settings)


@pytest.mark.parametrize(
    ("overrides", "mentions"),
    [
        (["metrics.rmse_reduction='median'"], ["metrics.rmse_reduction", "norm"]),
        (["metrics.rmse_window=[0.0, 40.0]"], ["metrics.rmse_window", "within the run"]),
        (["metrics.rmse_window=[0.0001, 0.0009]"], ["metrics.rmse_window", "no metric sample"]),
        (["metrics.rmse_window=['a', 1.0]"], ["metrics.rmse_window"]),
    ],
)
def test_bad_definitions_in_a_config_are_one_line(configs_dir, overrides, mentions):
    with pytest.raises(ConfigError) as caught:
        load_config(configs_dir / "arm_rise.toml", overrides)
    message = str(caught.value)
    assert "\n" not in message and message.startswith("metrics.rmse_")
    for word in mentions:
        assert word in message


def test_a_run_reports_its_rmse_definition_over_its_saved_samples(configs_dir, tmp_path):
    import xarray as xr

    out = tmp_path / "run"
    args = ["run", str(configs_dir / "arm_rise.toml"), "--set", "sim.t1=0.3"]
    args += ["--set", "metrics.rmse_reduction='sum'", "--set", "metrics.rmse_window=[0.1, 0.2]"]
    result = CliRunner().invoke(
        main, args + ["--out", str(out), "--quiet", "--no-figures"], env={"ROBUST_ADP_CACHE": ""}
    )
    assert result.exit_code == 0, result.output
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["rmse_reduction"] == "sum" and saved["rmse_window"] == [0.1, 0.2]
    with xr.open_dataset(out / "trajectory.nc", engine="h5netcdf") as ds:
        error = ds["sample.tracking_error"].values
        ts = ds["sample_time"].values
    kept = error[(ts > 0.1 - 1e-9) & (ts < 0.2 + 1e-9)]
    assert kept.shape[0] == 101
    expected = np.sum(np.sqrt(np.mean(kept**2, axis=0)))
    assert saved["rmse"] == pytest.approx(expected, rel=1e-12)


def test_a_bad_window_on_the_command_line_exits_2_and_writes_nothing(configs_dir, tmp_path):
    out = tmp_path / "run"
    args = ["run", str(configs_dir / "arm_rise.toml"), "--set", "metrics.rmse_window=[30.0, 40.0]"]
    result = CliRunner().invoke(main, args + ["--out", str(out)], env={"ROBUST_ADP_CACHE": ""})
    assert result.exit_code == 2
    assert result.output.strip().startswith("error: metrics.rmse_window")
    assert len(result.output.strip().splitlines()) == 1
    assert not out.exists()


def test_a_sweep_with_integrals_asks_for_them_and_samples_only_the_observer(configs_dir):
    """`integrals = true`: a sweep's solve carries the integrals and samples only what they
    cannot give (the observer's estimation error, for its convergence time); without an
    observer, no grid at all; by default, the sampled definitions and every field."""
    from robust_adp.sweep._sweep import _metric_options

    from . import _nondegenerate

    observed = _nondegenerate.observed_regulator()
    arm = load_config(configs_dir / "arm_rise.toml").loop
    assert _metric_options(observed, MetricSettings()) == {}
    assert _metric_options(observed, MetricSettings(integrals=True)) == {
        "integrals": True,
        "sampled": ("estimation_error",),
    }
    assert _metric_options(arm, MetricSettings(integrals=True)) == {
        "integrals": True,
        "sampled": (),
    }
