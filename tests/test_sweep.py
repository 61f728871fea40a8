"""Sweeps: batched equals single runs, sharding, failure isolation, resume, spec errors."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from types import SimpleNamespace

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import xarray as xr
from click.testing import CliRunner

import robust_adp as radp
from robust_adp import metrics
from robust_adp.cli import main
from robust_adp.config import build_loop, build_settings, load_config
from robust_adp.sweep import SpecError, expand, read_spec, run_sweep
from robust_adp.sweep._engine import STATUS, _status_code, paired_comparison

from .conftest import CONFIGS, ROOT

ARM = CONFIGS / "arm_rise.toml"


def write_spec(directory, body: str, name="spec.toml"):
    path = directory / name
    path.write_text(textwrap.dedent(body))
    return path


GRID = f"""
name = "grid"
base = "{ARM}"
set = ["sim.t1=0.3"]
chunk_size = 4

[[axis]]
path = "controller.ks"
values = [150.0, 210.0, 260.0]

[[axis]]
path = "controller.beta"
values = [2.0, 5.0]
"""


@pytest.fixture(scope="module")
def grid_sweep(tmp_path_factory):
    directory = tmp_path_factory.mktemp("grid")
    spec = write_spec(directory, GRID)
    return spec, run_sweep(spec, directory / "out", echo=lambda m: None)


def test_sweep_equals_a_loop_of_single_runs(grid_sweep):
    _, data = grid_sweep
    assert data.sizes["variant"] == 6
    assert list(data["status"].values) == ["ok"] * 6
    simulate = eqx.filter_jit(radp.simulate)
    for i in range(6):
        ks, beta = float(data["controller.ks"][i]), float(data["controller.beta"][i])
        config = load_config(
            ARM, ["sim.t1=0.3", f"controller.ks=[{ks}, {ks}]", f"controller.beta={beta}"]
        )
        traj = simulate(
            build_loop(config),
            0.3,
            settings=build_settings(config.sim).without_reverse_mode(),
            output_dt=0.3,
        )
        # The sweep integrates its variants in lockstep (common steps), a single run on its
        # own steps: both are within tolerance of the truth (tests/test_lockstep.py), and the
        # ill-conditioned learning turns the different step sequences into ~1e-4 relative
        # differences of the weights at 0.3 s. The variants differ from each other by far more
        # (this test would catch a variant landing in the wrong place).
        np.testing.assert_allclose(data["rmse"][i], metrics.rmse(traj.tracking_error), rtol=1e-5)
        np.testing.assert_allclose(data["energy"][i], metrics.energy(traj.plant_input), rtol=1e-5)
        weights = traj.final_state.learner.critic_weights
        assert np.linalg.norm(data["final_critic_weights"][i] - weights) < 1e-3 * np.linalg.norm(
            weights
        )


def test_grid_coordinates_are_the_product_of_the_axes(grid_sweep):
    _, data = grid_sweep
    pairs = set(zip(data["controller.ks"].values, data["controller.beta"].values, strict=True))
    assert pairs == {(k, b) for k in (150.0, 210.0, 260.0) for b in (2.0, 5.0)}


def test_expand_orders_zip_groups_by_first_appearance_with_every_grid_endpoint(tmp_path):
    """Zip groups are one factor each, placed where their first member stands (here ks and
    beta around alpha), a one-member group included; linspace and logspace end at stop."""
    spec = write_spec(
        tmp_path,
        f"""
        name = "order"
        base = "{ARM}"
        [[axis]]
        path = "controller.ks.0"
        linspace = [100.0, 200.0, 3]
        zip = "g"
        [[axis]]
        path = "controller.alpha.0"
        logspace = [0.0, 2.0, 3]
        [[axis]]
        path = "controller.beta"
        values = [1.0, 2.0, 3.0]
        zip = "g"
        [[axis]]
        path = "learner.kc"
        values = [800.0, 400.0]
        zip = "h"
        """,
    )
    variants = expand(*read_spec(spec))
    names = ["controller.ks.0", "controller.alpha.0", "controller.beta", "learner.kc"]
    got = [tuple(v.values[n] for n in names) for v in variants]
    expected = [
        (ks, alpha, beta, kc)
        for ks, beta in ((100.0, 1.0), (150.0, 2.0), (200.0, 3.0))
        for alpha in (1.0, 10.0, 100.0)
        for kc in (800.0, 400.0)
    ]
    np.testing.assert_allclose(np.array(got), np.array(expected), rtol=1e-15)
    assert variants[5].raw["controller"]["ks"] == [100.0, 210.0]
    assert variants[5].raw["learner"]["kc"] == 400.0


@pytest.mark.parametrize(
    "result, finite, status",
    [
        ("successful", True, "ok"),
        ("successful", False, "non_finite"),
        ("max_steps_reached", True, "step_limit"),
        ("max_steps_reached", False, "non_finite"),
        ("event_occurred", True, "failed"),
    ],
)
def test_status_of_a_variant(result, finite, status):
    """A solve that succeeds with a non-finite state is not ok; a step limit is told apart
    from other failures."""
    traj = SimpleNamespace(result=getattr(dfx.RESULTS, result), final_finite=jnp.asarray(finite))
    assert STATUS[int(_status_code(traj))] == status


def test_paired_comparison_counts_where_the_second_base_is_lower():
    status = ["ok", "ok", "ok", "ok", "ok", "ok", "ok", "non_finite"]
    data = xr.Dataset(
        {
            "rmse": ("variant", [1.0, 2.0, 3.0, 4.0, 0.5, 3.0, 2.0, 0.1]),
            "status": ("variant", np.array(status, dtype=object)),
        },
        coords={"base": ("variant", np.array(["a"] * 4 + ["b"] * 4, dtype=object))},
    )
    out = paired_comparison(data, "a", "b")
    # The fourth pair is left out (b failed); b is lower in pairs 1 and 3 of the other three.
    assert out["pairs"] == 3
    assert out["fraction_b_lower_rmse"] == pytest.approx(2 / 3)


def test_plot_writes_curves_and_heatmaps_of_a_grid(grid_sweep, tmp_path):
    spec, data = grid_sweep
    result = CliRunner().invoke(
        main, ["plot", str(spec.parent / "out"), "--out", str(tmp_path)], env={"MPLBACKEND": ""}
    )
    assert result.exit_code == 0, result.output
    names = {p.name for p in tmp_path.iterdir()}
    assert "curve_rmse_controller.ks.png" in names, names
    assert any(name.startswith("heatmap_rmse_") for name in names), names
    for name in names:
        assert (tmp_path / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name


def test_sharded_over_two_host_devices_equals_one_device(tmp_path, grid_sweep):
    assert len(jax.local_devices()) == 2, "conftest sets two host devices"
    spec, sharded = grid_sweep
    single = run_sweep(spec, tmp_path / "one", devices=jax.local_devices()[:1], echo=lambda m: None)
    # Two devices hold two lockstep batches of 2 variants, one device one batch of 4: the
    # common steps differ, so the results agree to the solver's accuracy, not to rounding.
    for key in ("rmse", "energy"):
        np.testing.assert_allclose(sharded[key], single[key], rtol=1e-5)
    weights = single["final_critic_weights"].values
    difference = sharded["final_critic_weights"].values - weights
    assert np.all(np.linalg.norm(difference, axis=1) < 1e-3 * np.linalg.norm(weights, axis=1))


DIVERGING = f"""
name = "diverging"
base = "{ARM}"
set = ["sim.t1=0.2", "sim.max_steps=800"]
chunk_size = 4
stepping = "{{stepping}}"

[[axis]]
path = "learner.kc"
values = [{{values}}]
"""


def test_a_diverging_variant_is_flagged_and_spoils_nothing(tmp_path):
    # kc = 1e5 and 1e6 need more than 800 steps (alone: over 3000 and ~1040; kc = 800 and
    # 400 need ~380 and ~300): each device's lockstep batch fails and falls back to
    # independent steps per variant; the reference sweep takes those directly. (A variant
    # that turns non-finite instead is left out of the common step: test_lockstep.)
    bad = write_spec(
        tmp_path,
        DIVERGING.format(values="800.0, 1e5, 1e6, 400.0", stepping="lockstep"),
        "bad.toml",
    )
    good = write_spec(
        tmp_path, DIVERGING.format(values="800.0, 400.0", stepping="independent"), "good.toml"
    )
    with_bad = run_sweep(bad, tmp_path / "bad", echo=lambda m: None)
    without = run_sweep(good, tmp_path / "good", echo=lambda m: None)
    assert list(with_bad["status"].values.astype(str)) == ["ok", "step_limit", "step_limit", "ok"]
    assert np.isnan(with_bad["rmse"][1])
    for key in ("rmse", "energy", "final_critic_weights"):
        np.testing.assert_allclose(with_bad[key][[0, 3]], without[key], rtol=1e-7)
    summary = json.loads(with_bad.attrs["summary"])
    assert summary["status"] == {"ok": 2, "step_limit": 2}
    assert summary["base"]["rmse"]["max"] == pytest.approx(float(np.nanmax(without["rmse"])))


RESUMABLE = f"""
name = "resumable"
base = "{ARM}"
set = ["sim.t1=3.0"]
chunk_size = 1

[[axis]]
path = "controller.beta"
linspace = [1.0, 8.0, 8]
"""


def _cli(*args):
    env = dict(
        os.environ, ROBUST_ADP_CACHE="", XLA_FLAGS="--xla_force_host_platform_device_count=1"
    )
    return [sys.executable, "-m", "robust_adp.cli", *args], env


def test_kill_and_resume_gives_the_uninterrupted_dataset(tmp_path):
    spec = write_spec(tmp_path, RESUMABLE)
    out = tmp_path / "killed"
    command, env = _cli("sweep", str(spec), "--out", str(out))
    process = subprocess.Popen(
        command, env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    deadline = time.time() + 240
    while not (out / "chunks" / "chunk_00001.nc").exists() and time.time() < deadline:
        time.sleep(0.02)
    process.send_signal(signal.SIGKILL)
    process.wait()
    finished = sorted((out / "chunks").glob("chunk_*.nc"))
    assert 2 <= len(finished) < 8, "the kill must land mid-sweep"
    assert not (out / "results.nc").exists()
    resumed = subprocess.run(command, env=env, cwd=ROOT, capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    assert f"({len(finished)} of this shard's 8 already done)" in resumed.stdout
    whole = run_sweep(
        spec, tmp_path / "whole", devices=jax.local_devices()[:1], echo=lambda m: None
    )
    again = xr.load_dataset(out / "results.nc", engine="h5netcdf")
    xr.testing.assert_allclose(again.drop_attrs(), whole.drop_attrs(), rtol=1e-12)
    assert again.attrs["fingerprint"] == whole.attrs["fingerprint"]


def test_a_changed_spec_is_refused(tmp_path, grid_sweep):
    spec, _ = grid_sweep
    out = spec.parent / "out"
    with pytest.raises(SpecError, match="different spec"):
        run_sweep(spec, out, overrides=["controller.alpha=[1.0, 2.0]"], echo=lambda m: None)


def test_shards_merge_into_the_whole(tmp_path, grid_sweep):
    spec, whole = grid_sweep
    for index in (0, 1):
        part = run_sweep(spec, tmp_path / f"s{index}", shard=(index, 2), echo=lambda m: None)
        assert part is None
    from robust_adp.sweep import merge

    merged = merge([tmp_path / "s0", tmp_path / "s1"], tmp_path / "merged", echo=lambda m: None)
    xr.testing.assert_allclose(merged.drop_attrs(), whole.drop_attrs(), rtol=1e-7)


def test_monte_carlo_is_seeded_and_percent_stays_in_range(tmp_path):
    spec = write_spec(
        tmp_path,
        f"""
        name = "mc"
        base = "{ARM}"
        [monte_carlo]
        samples = 200
        seed = 3
        [[monte_carlo.param]]
        path = "plant.zeta.0"
        percent = 10.0
        [[monte_carlo.param]]
        path = "initial.q.0"
        normal = [0.5, 0.1]
        """,
    )
    first = expand(*read_spec(spec))
    second = expand(*read_spec(spec))
    zeta = np.array([v.values["plant.zeta.0"] for v in first])
    assert zeta.min() >= 4.5 and zeta.max() <= 5.5 and zeta.std() > 0.2
    assert [v.values for v in first] == [v.values for v in second]
    assert first[7].raw["plant"]["zeta"][0] == zeta[7]


@pytest.mark.parametrize(
    "body, words",
    [
        ('[[axis]]\npath = "controller.nope"\nvalues = [1.0]', "controller.nope"),
        ('[[axis]]\npath = "controller.ks"\nvalues = []', "values is empty"),
        ('[[axis]]\npath = "controller.ks"\nlinspace = [1.0, 2.0, 0]', "positive count"),
        ('[[axis]]\npath = "controller.ks"\nlinspace = [1.0, 2.0, -3]', "positive count"),
        (
            '[[axis]]\npath = "controller.ks"\nvalues = [1.0]\nlinspace = [1.0, 2.0, 3]',
            "exactly one",
        ),
        ('[[axis]]\npath = "learner.Q"\nvalues = [1.0]', "matrix"),
        ('[[axis]]\npath = "controller.kind"\nvalues = [1.0]', "not a numeric"),
        ('[[axis]]\npath = "sim.t1"\nvalues = [1.0]', "separate sweeps"),
        (
            '[[axis]]\npath = "controller.ks"\nvalues = [1.0, 2.0]\nzip = "g"\n'
            '[[axis]]\npath = "controller.beta"\nvalues = [1.0]\nzip = "g"',
            "different lengths",
        ),
        ('bogus = 1\n[[axis]]\npath = "controller.ks"\nvalues = [1.0]', "unknown key"),
        ("", "at least one"),
        (
            '[monte_carlo]\nsamples = -5\n[[monte_carlo.param]]\npath = "initial.q.0"\n'
            "uniform = [0.0, 1.0]",
            "monte_carlo.samples",
        ),
    ],
)
def test_spec_errors_are_one_line_with_exit_2(tmp_path, body, words):
    spec = write_spec(tmp_path, f'name = "bad"\nbase = "{ARM}"\n' + body)
    with pytest.raises(SpecError) as info:
        expand(*read_spec(spec))
    assert "\n" not in str(info.value) and words in str(info.value)
    result = CliRunner().invoke(main, ["sweep", str(spec), "--out", str(tmp_path / "out")])
    assert result.exit_code == 2
    assert result.output.strip().startswith("error:") and len(result.output.splitlines()) == 1
    if words not in ("unknown key", "values is empty"):
        return  # a real process (exit status, no traceback) for two of them: seconds each
    command, env = _cli("sweep", str(spec), "--out", str(tmp_path / "out"))
    result = subprocess.run(command, env=env, cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and "Traceback" not in result.stderr


@pytest.mark.slow
@pytest.mark.ci
def test_loops_with_resets_sweep_like_single_runs(tmp_path):
    """Covariance-reset loops are vmapped with their own steps (no lockstep); results equal
    single runs. (About two minutes: 6 s of the vessel, each variant also at rtol 1e-11.)"""
    vessel = CONFIGS / "vessel_no_ndo.toml"
    spec = write_spec(
        tmp_path,
        f"""
        name = "resets"
        base = "{vessel}"
        set = ["sim.t1=6.0"]
        chunk_size = 4
        [[axis]]
        path = "learner.kc"
        values = [0.5, 1.0, 2.0]
        """,
    )
    data = run_sweep(spec, tmp_path / "out", echo=lambda m: None)
    assert list(data["status"].values.astype(str)) == ["ok"] * 3
    assert int(data["num_events"][1]) >= 1
    simulate = eqx.filter_jit(radp.simulate)
    for i, kc in enumerate((0.5, 1.0, 2.0)):
        config = load_config(vessel, ["sim.t1=6.0", f"learner.kc={kc}"])
        settings = build_settings(config.sim).without_reverse_mode()
        traj, tight = (
            simulate(build_loop(config), 6.0, settings=s, output_dt=6.0)
            for s in (settings, dataclasses.replace(settings, rtol=1e-11, atol=1e-11))
        )
        assert int(data["num_events"][i]) == int(traj.num_events)
        # The vmapped code rounds differently from the single run's, which flips borderline
        # step acceptances (349 against 342 steps for kc = 0.5): equal at the level of the
        # solver's own global error, measured here against rtol 1e-11 (2e-7 to 3e-7 in the
        # weights at the config's rtol of 1e-8), not to the last bits (measured: 1.3e-8 in
        # RMSE, 3e-9 to 4e-8 in the weights).
        np.testing.assert_allclose(data["rmse"][i], metrics.rmse(traj.tracking_error), rtol=1e-7)
        weights = traj.final_state.learner.critic_weights
        own_error = np.max(np.abs(weights - tight.final_state.learner.critic_weights))
        gap = np.max(np.abs(data["final_critic_weights"][i] - weights))
        assert gap <= own_error


def test_sensitivities_agree_with_central_finite_differences(tmp_path):
    """Forward-mode d(metric)/d(parameter) against central differences of single runs."""
    common = ["sim.t1=0.2", "controller.sign_width=0.05"]
    spec = write_spec(
        tmp_path,
        f"""
        name = "sens"
        base = "{ARM}"
        set = {common + ["sim.rtol=1e-10", "sim.atol=1e-10"]}
        chunk_size = 2
        [output]
        sensitivities = true
        [[axis]]
        path = "controller.beta"
        values = [3.0]
        [[axis]]
        path = "controller.ks"
        values = [210.0]
        """.replace("'", '"'),
    )
    data = run_sweep(spec, tmp_path / "out", echo=lambda m: None)
    assert list(data["parameter"].values) == ["controller.beta", "controller.ks"]
    simulate = eqx.filter_jit(radp.simulate)
    tight = common + ["sim.rtol=1e-12", "sim.atol=1e-12"]

    def run(beta, ks):
        config = load_config(
            ARM, tight + [f"controller.beta={beta}", f"controller.ks=[{ks}, {ks}]"]
        )
        traj = simulate(build_loop(config), 0.2, settings=build_settings(config.sim), output_dt=0.2)
        return np.array([metrics.rmse(traj.tracking_error), metrics.energy(traj.plant_input)])

    fd_beta = (run(3.0 + 1e-3, 210.0) - run(3.0 - 1e-3, 210.0)) / 2e-3
    fd_ks = (run(3.0, 210.01) - run(3.0, 209.99)) / 0.02
    for k, fd in enumerate((fd_beta, fd_ks)):
        ad = np.array([data["d_rmse"][0, k], data["d_energy"][0, k]])
        np.testing.assert_allclose(ad, fd, rtol=1e-4)
    assert abs(float(data["d_rmse"][0, 0])) > 0 and abs(float(data["d_energy"][0, 1])) > 1.0
