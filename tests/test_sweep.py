"""Sweeps: batched equals single runs, grid-shaped results, sensitivities, sharding, failure
isolation, resume, spec errors."""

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
from robust_adp import SimulationSettings, metrics
from robust_adp._axes import apply, variants
from robust_adp.app import sweep_dataset
from robust_adp.app.cli import main
from robust_adp.app.config import load_config
from robust_adp.app.sweep import (
    SpecError,
    expand,
    paired_comparison,
    read_spec,
    run_sweep,
    spec_axes,
)
from robust_adp.engine import status_code as _status_code
from robust_adp.sweep import STATUS

from . import _arm, _nondegenerate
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


# The solves `grid_sweep` traced, by the engine function's name, in the order traced.
GRID_TRACES: list[str] = []


@pytest.fixture(scope="module")
def grid_sweep(tmp_path_factory):
    from robust_adp.app import _export_cache
    from robust_adp.sweep import _sweep

    directory = tmp_path_factory.mktemp("grid")
    spec = write_spec(directory, GRID)
    # What this process traced before (another file's sweep of the same structure) would be
    # served without a trace: count from nothing.
    jax.clear_caches()
    _export_cache._EXPORTED.clear()
    _export_cache._PREPARED.clear()
    with pytest.MonkeyPatch.context() as patch:
        for name in ("simulate", "simulate_lockstep"):

            def counted(*args, _name=name, _original=getattr(_sweep, name), **kwargs):
                GRID_TRACES.append(_name)
                return _original(*args, **kwargs)

            patch.setattr(_sweep, name, counted)
        result = run_sweep(spec, directory / "out", echo=lambda m: None)
    return spec, result


def test_a_sweep_traces_its_solve_once_for_every_block_and_device(grid_sweep):
    """Six variants in chunks of 4: two blocks, each split over the two host devices, all
    run by the lockstep batch traced once (its blocks padded to one shape)."""
    _, result = grid_sweep
    assert result["status"].size == 6 and len(jax.local_devices()) == 2
    assert GRID_TRACES == ["simulate_lockstep"]


def test_sweep_equals_a_loop_of_single_runs(grid_sweep):
    """Each point of the grid, selected by its values on the results read back from the
    store (`ds.sel` on both axes, and the nearest value of one), holds the metrics of that
    variant run alone."""
    spec, _ = grid_sweep
    with xr.open_zarr(spec.parent / "out" / "results.zarr", consolidated=False) as stored:
        data = stored.load()
    assert dict(data["status"].sizes) == {"ks": 3, "beta": 2}
    assert (data["status"].values == "ok").all()
    simulate = eqx.filter_jit(radp.simulate)
    for ks in (150.0, 210.0, 260.0):
        for beta in (2.0, 5.0):
            study = load_config(
                ARM, ["sim.t1=0.3", f"controller.ks=[{ks}, {ks}]", f"controller.beta={beta}"]
            )
            options = study.sim.without_reverse_mode().simulate_options()
            traj = simulate(study.loop, 0.3, **(options | {"output_dt": 0.3}))
            point = data.sel(ks=ks, beta=beta)
            # The sweep integrates its variants in lockstep (common steps), a single run on its
            # own steps: both are within tolerance of the truth (tests/test_lockstep.py), and
            # the ill-conditioned learning turns the different step sequences into ~1e-4
            # relative differences of the weights at 0.3 s. The variants differ from each other
            # by far more (this test would catch a variant landing in the wrong place).
            rmse, energy = metrics.rmse(traj.tracking_error), metrics.energy(traj.plant_input)
            np.testing.assert_allclose(point["rmse"], rmse, rtol=1e-5)
            np.testing.assert_allclose(point["energy"], energy, rtol=1e-5)
            weights = traj.final_state.learner.critic_weights
            gap = np.linalg.norm(point["final_critic_weights"] - weights)
            assert gap < 1e-3 * np.linalg.norm(weights)
            if ks == 210.0:
                nearest = data.sel(ks=200.0, method="nearest").sel(beta=beta)
                np.testing.assert_allclose(nearest["energy"], energy, rtol=1e-5)


def test_grid_coordinates_are_the_product_of_the_axes(grid_sweep):
    """One dimension per axis, named after its leaf, holding the axis's values; every
    variable of a variant spans both."""
    _, data = grid_sweep
    np.testing.assert_array_equal(data["ks"].values, [150.0, 210.0, 260.0])
    np.testing.assert_array_equal(data["beta"].values, [2.0, 5.0])
    for name in ("rmse", "energy", "num_steps", "status", "invalid_reason"):
        assert data[name].dims == ("ks", "beta"), name
    assert data["final_critic_weights"].dims == ("ks", "beta", "weight")
    assert data["ideal_weights"].dims == ("weight",)


def test_expand_orders_zip_groups_by_first_appearance_with_every_grid_endpoint(tmp_path):
    """Zip groups are one factor each, placed where their first member stands (here ks and
    beta around alpha), a one-member group included; linspace and logspace end at stop; a
    row sets exactly its leaves."""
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
    spec, studies = read_spec(spec)
    table = expand(spec, studies)["base"]
    names, paths, _ = variants(studies["base"].loop, spec_axes(spec))
    assert names == ["controller.ks.0", "controller.beta", "controller.alpha.0", "learner.kc"]
    expected = [
        (ks, beta, alpha, kc)
        for ks, beta in ((100.0, 1.0), (150.0, 2.0), (200.0, 3.0))
        for alpha in (1.0, 10.0, 100.0)
        for kc in (800.0, 400.0)
    ]
    np.testing.assert_allclose(table, np.array(expected), rtol=1e-15)
    loop = apply(studies["base"].loop, paths, table[5])
    np.testing.assert_array_equal(loop.controller.ks, [100.0, 210.0])
    np.testing.assert_array_equal(loop.controller.alpha, [100.0, 149.0])
    assert float(loop.learner.kc) == 400.0 and float(loop.controller.beta) == 1.0


@pytest.mark.parametrize(
    "result, finite, status",
    [
        ("successful", True, "ok"),
        ("successful", False, "non_finite"),
        ("max_steps_reached", True, "step_limit"),
        ("max_steps_reached", False, "non_finite"),
        ("dt_min_reached", True, "non_finite"),
        ("event_occurred", True, "failed"),
    ],
)
def test_status_of_a_variant(result, finite, status):
    """A solve that succeeds with a non-finite state is not ok; a step limit is told apart
    from other failures."""
    traj = SimpleNamespace(result=getattr(dfx.RESULTS, result), final_finite=jnp.asarray(finite))
    assert STATUS[int(_status_code(traj))] == status


def test_paired_comparison_counts_where_the_second_base_is_lower():
    status = [["ok", "ok", "ok", "ok"], ["ok", "ok", "ok", "non_finite"]]
    data = xr.Dataset(
        {
            "rmse": (("base", "sample"), [[1.0, 2.0, 3.0, 4.0], [0.5, 3.0, 2.0, 0.1]]),
            "status": (("base", "sample"), np.array(status, dtype=object)),
        },
        coords={"base": np.array(["a", "b"], dtype=object)},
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
    assert {"curve_rmse_ks.png", "curve_rmse_beta.png"} <= names, names
    assert "heatmap_rmse.png" in names, names  # one base: no label in the name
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


@pytest.mark.slow
@pytest.mark.ci
def test_a_diverging_variant_is_flagged_and_spoils_nothing(tmp_path):
    # kc = 1e5 and 1e6 need more than 800 steps (alone: over 3000 and ~1040; kc = 800 and
    # 400 need ~380 and ~300): each device's lockstep batch fails and falls back to
    # independent steps per variant; the reference sweep takes those directly. (A variant
    # that turns non-finite instead is left out of the common step, test_lockstep, and its
    # batch is rerun just the same: the tests below.)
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


# kc = 1e300 (and 1e250) overflows the critic's update at the first step: in a lockstep batch
# the variant is dropped from the common steps at once; on its own steps its trials are
# rejected until one is not finite even at the smallest step (`DivergenceStop`). Next to
# healthy gains, 0.2 s of the arm. The settings, the axis and four variants (two per device)
# are those of `DIVERGING`, so that test's compiled solves serve these too.
OVERFLOWING = (1e300, 1e250)
HEALTHY = (800.0, 400.0, 600.0)


@pytest.fixture(scope="module")
def overflowing():
    assert len(jax.local_devices()) == 2, "conftest sets two host devices"
    study = _arm.config("arm_rise", "sim.t1=0.2", "sim.max_steps=800")
    tight = dataclasses.replace(study.sim, rtol=1e-11, atol=1e-11, max_steps=100_000)

    def run(kc, sim=study.sim, **options):
        axes = [radp.Grid("learner.kc", list(kc))]
        return sweep_dataset(study.loop, axes, sim=sim, metrics=study.metrics, **options)

    bad, worse = OVERFLOWING
    healthy_with_bad = (HEALTHY[0], bad, *HEALTHY[1:])  # the first device holds 800 and bad
    return SimpleNamespace(
        alone={kc: run([kc]) for kc in OVERFLOWING},
        with_healthy=run(healthy_with_bad),
        # The last block of a sweep in blocks of 3 holds the overflowing variant only, padded
        # with copies of it to the compiled size.
        only_row_of_its_block=run((*HEALTHY, bad), chunk_size=3, block=1),
        with_overflowing=run((bad, worse, *HEALTHY[1:])),
        without=run(HEALTHY),
        without_independent=run(HEALTHY, stepping="independent"),
        without_tight=run(HEALTHY, tight),
    )


@pytest.mark.slow
@pytest.mark.ci
def test_a_diverging_variant_has_its_own_status_whatever_its_batch_mates(overflowing):
    """Alone (a sweep of it only), as the only row of its block (its device batch padded with
    copies of it), next to a healthy variant and next to another overflowing one: the same
    status, non_finite, from the variant's own steps: its lockstep batch is rerun on
    independent steps, where the solve stops once no trial is finite at the smallest step."""
    for kc, alone in overflowing.alone.items():
        assert list(alone["status"].values) == ["non_finite"], kc
        # Stopped at the smallest step, long before the step limit (800).
        assert int(alone["num_steps"].values[0]) < 100, kc
    expected = "non_finite"
    cases = {
        "only row of its block": overflowing.only_row_of_its_block["status"].values[0],
        "with healthy mates": overflowing.with_healthy["status"].values[1],
        "with an overflowing mate": overflowing.with_overflowing["status"].values[0],
        "as that mate": overflowing.with_overflowing["status"].values[1],
    }
    assert cases == dict.fromkeys(cases, expected)
    assert np.isnan(overflowing.with_healthy["rmse"].values[1])
    assert list(overflowing.with_healthy["status"].values[[0, 2, 3]]) == ["ok"] * 3


@pytest.mark.slow
@pytest.mark.ci
def test_the_batch_mate_of_a_diverging_variant_keeps_its_own_values(overflowing):
    """kc = 800 shares a device batch with kc = 1e300. Its metrics are those it gets on its
    own steps in a sweep without the overflowing variant, to within 1e-3 of its solver error
    (measured: bit for bit; vmapped solves of one shape do not see each other); in lockstep
    next to the overflowing variant they moved by about the solver error (the common steps
    shrunk by the dropped variant). Against the default (lockstep) sweep without it they are
    within the two runs' own errors, each measured against rtol 1e-11: a diverging batch-mate
    moves a variant by no more than the solver's error."""
    runs = (
        overflowing.with_healthy,
        overflowing.without_independent,
        overflowing.without,
        overflowing.without_tight,
    )
    assert list(overflowing.without["status"].values) == ["ok"] * 3
    # On its own steps: the step count of the independent sweep (378), not of lockstep.
    assert int(runs[0]["num_steps"][0]) == int(runs[1]["num_steps"][0])
    for key in ("rmse", "energy", "critic_weight_error", "actor_weight_error"):
        got, own, common, truth = (float(run[key][0]) for run in runs)
        own_error, common_error = abs(own - truth), abs(common - truth)
        assert own_error > 0 and common_error > 0, key
        assert abs(got - own) <= 1e-3 * own_error, (key, got - own, own_error)
        assert abs(got - common) <= own_error + common_error, key
    for key in ("final_critic_weights", "final_actor_weights"):
        got, own, common, truth = (run[key].values[0] for run in runs)
        own_error, common_error = np.linalg.norm(own - truth), np.linalg.norm(common - truth)
        assert np.linalg.norm(got - own) <= 1e-3 * own_error, key
        assert np.linalg.norm(got - common) <= own_error + common_error, key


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
    return [sys.executable, "-m", "robust_adp.app.cli", *args], env


@pytest.mark.slow
@pytest.mark.ci
def test_kill_and_resume_gives_the_uninterrupted_dataset(tmp_path):
    """The driving process killed (SIGKILL) once some blocks are marked done and before all
    are; the same command again runs only the others, and the store ends as an uninterrupted
    sweep's (its netCDF export too)."""
    spec = write_spec(tmp_path, RESUMABLE)
    out = tmp_path / "killed"
    command, env = _cli("sweep", str(spec), "--out", str(out))
    process = subprocess.Popen(
        command, env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    deadline = time.time() + 240
    while not (out / "done" / "block_000001.json").exists() and time.time() < deadline:
        time.sleep(0.02)
    process.send_signal(signal.SIGKILL)
    process.wait()
    finished = sorted((out / "done").glob("block_*.json"))
    assert 2 <= len(finished) < 8, "the kill must land mid-sweep"
    resumed = subprocess.run(command, env=env, cwd=ROOT, capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    assert f"({len(finished)} of this shard's 8 already done)" in resumed.stdout
    whole = run_sweep(
        spec, tmp_path / "whole", devices=jax.local_devices()[:1], echo=lambda m: None
    )
    with xr.open_zarr(out / "results.zarr", consolidated=False) as stored:
        again = stored.load()
    xr.testing.assert_allclose(again.drop_attrs(), whole.drop_attrs(), rtol=1e-12)
    assert again.attrs["fingerprint"] == whole.attrs["fingerprint"]
    assert list(again["status"].values) == ["ok"] * 8
    exported = tmp_path / "results.nc"
    result = CliRunner().invoke(main, ["export", str(out), str(exported)])
    assert result.exit_code == 0, result.output
    xr.testing.assert_identical(xr.load_dataset(exported, engine="h5netcdf"), again)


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
    from robust_adp.app.sweep import merge

    merged = merge([tmp_path / "s0", tmp_path / "s1"], tmp_path / "merged", echo=lambda m: None)
    xr.testing.assert_allclose(merged.drop_attrs(), whole.drop_attrs(), rtol=1e-7)


def test_monte_carlo_is_seeded_and_percent_stays_in_range(tmp_path):
    path = write_spec(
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
    spec, studies = read_spec(path)
    first, second = (expand(*read_spec(path))["base"] for _ in range(2))
    zeta = first[:, 0]
    assert zeta.min() >= 4.5 and zeta.max() <= 5.5 and zeta.std() > 0.2
    np.testing.assert_array_equal(first, second)
    _, paths, _ = variants(studies["base"].loop, spec_axes(spec))
    loop = apply(studies["base"].loop, paths, first[7])
    assert float(loop.plant.zeta[0]) == zeta[7] and float(loop.initial.q[0]) == first[7, 1]
    np.testing.assert_array_equal(loop.plant.zeta[1:], studies["base"].loop.plant.zeta[1:])


@pytest.mark.parametrize(
    "body, words",
    [
        ('[[axis]]\npath = "controller.nope"\nvalues = [1.0]', "axis controller.nope: RISE has no"),
        ('[[axis]]\npath = "controller.ks0"\nname = "ks0"\nvalues = [1.0]', "axis ks0: controller"),
        ('[[axis]]\npath = "controller.ks"\nvalues = []', "values is empty"),
        (
            '[[axis]]\npath = "controller.ks"\nlinspace = [1.0, 2.0, 0]',
            "axis.0.linspace.2: Input should be greater than 0",
        ),
        (
            '[[axis]]\npath = "controller.ks"\nlinspace = [1.0, 2.0, -3]',
            "axis.0.linspace.2: Input should be greater than 0",
        ),
        (
            '[[axis]]\npath = "controller.ks"\nvalues = [1.0]\nlinspace = [1.0, 2.0, 3]',
            "exactly one",
        ),
        ('[[axis]]\npath = "controller"\nvalues = [1.0]', "not a numeric leaf"),
        ('[[axis]]\npath = "controller.subtract_initial"\nvalues = [1.0]', "static field"),
        ('[[axis]]\npath = "controller.ks.2"\nvalues = [1.0]', "out of range"),
        ('[[axis]]\npath = "sim.t1"\nvalues = [1.0]', "separate sweeps"),
        (
            '[[axis]]\npath = "controller.ks"\nvalues = [1.0, 2.0]\nzip = "g"\n'
            '[[axis]]\npath = "controller.beta"\nvalues = [1.0]\nzip = "g"',
            "equal lengths",
        ),
        (
            '[monte_carlo]\nsamples = 2\n[[monte_carlo.param]]\npath = "plant.zeta"\npercent = 5.0',
            "percent needs a scalar leaf",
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
    assert not (tmp_path / "out").exists()
    if words not in ("unknown key", "values is empty"):
        return  # a real process (exit status, no traceback) for two of them: seconds each
    command, env = _cli("sweep", str(spec), "--out", str(tmp_path / "out"))
    result = subprocess.run(command, env=env, cwd=ROOT, capture_output=True, text=True)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and "Traceback" not in result.stderr


@pytest.mark.slow
@pytest.mark.ci
@pytest.mark.parametrize("stepping", ["independent", "lockstep"])
def test_loops_with_resets_sweep_like_single_runs(tmp_path, stepping):
    """Covariance-reset loops, each variant on its own steps (vmapped) or in lockstep (each
    variant's resets its own): the results equal single runs to the solver's error. (About
    two minutes each: 6 s of the vessel, each variant also at rtol 1e-11.)"""
    vessel = CONFIGS / "vessel_no_ndo.toml"
    spec = write_spec(
        tmp_path,
        f"""
        name = "resets"
        base = "{vessel}"
        set = ["sim.t1=6.0"]
        chunk_size = 4
        stepping = "{stepping}"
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
        study = load_config(vessel, ["sim.t1=6.0", f"learner.kc={kc}"])
        sim = study.sim.without_reverse_mode()
        # Forward mode: the integration loop a sweep's variants run on.
        forward = {"output_dt": 6.0, "adjoint": dfx.ForwardMode()}
        traj, tight = (
            simulate(study.loop, 6.0, **(s.simulate_options() | forward))
            for s in (sim, dataclasses.replace(sim, rtol=1e-11, atol=1e-11))
        )
        assert int(data["num_events"][i]) == int(traj.num_events)
        weights = traj.final_state.learner.critic_weights
        own_error = np.max(np.abs(weights - tight.final_state.learner.critic_weights))
        gap = np.max(np.abs(data["final_critic_weights"][i] - weights))
        rmse = metrics.rmse(traj.tracking_error)
        if stepping == "independent":
            # The single run's steps, vmapped: equal but for the rounding of the vmapped
            # code, far inside the solver's own global error (measured against rtol 1e-11).
            assert int(data["num_steps"][i]) == int(traj.num_steps)
            np.testing.assert_allclose(data["rmse"][i], rmse, rtol=1e-10)
            assert gap <= 1e-3 * own_error
        else:
            # Common steps, the smallest any variant needs: a variant's local error is within
            # tolerance at every step, its global error of the same order as alone.
            np.testing.assert_allclose(data["rmse"][i], rmse, rtol=1e-6)
            tight_weights = tight.final_state.learner.critic_weights
            lockstep_error = np.max(np.abs(data["final_critic_weights"][i] - tight_weights))
            assert lockstep_error <= 5 * own_error


# A loop built in Python (no config): RISE on the arm, no learner, a smooth sign so that the
# metrics are differentiable; one second of it.
SIM = SimulationSettings(t1=1.0, rtol=1e-7, atol=1e-7, sample_dt=1e-3, output_dt=1e-2)
TIGHT = dataclasses.replace(SIM, rtol=1e-10, atol=1e-10)


@pytest.fixture(scope="module")
def rise_arm():
    return radp.ClosedLoop(
        plant=radp.plants.TwoLinkArm(zeta=[5.0, 1.0, 1.0, 1.2, 9.81]),
        reference=radp.references.LinearExosystem(
            generator=[[0.0, 1.0], [-1.0, 0.0]], offset=[0.0, 0.0], initial=[0.0, 3.0]
        ),
        error_system=radp.error_systems.SlidingVariableErrorSystem(a1=[[15.6, 10.6], [10.6, 10.4]]),
        initial=radp.plants.MechanicalState(q=jnp.array([0.5, 0.0]), dq=jnp.array([0.9, 0.8])),
        disturbance=radp.disturbances.SinusoidalDisturbance(
            amplitude=[50.0, 50.0], frequency=[1.0, 1.0], phase=[0.0, np.pi / 2]
        ),
        controller=radp.controllers.RISE(ks=[210.0, 210.0], alpha=[9.3, 149.0], beta=5.0),
        learner=radp.learning.NoLearner(),
    )


@pytest.fixture(scope="module")
def single_run():
    """The metrics of one variant run alone, at `SIM` or at `TIGHT` (one compile each)."""
    simulate = eqx.filter_jit(radp.simulate)

    def run(loop, sim):
        traj = simulate(loop, sim.t1, **(sim.simulate_options() | {"output_dt": sim.t1}))
        return np.array([metrics.rmse(traj.tracking_error), metrics.energy(traj.plant_input)])

    return run


def test_python_sweep_equals_single_runs_within_the_solver_error(rise_arm, single_run):
    """A grid times Monte Carlo draws over a loop built in Python, in lockstep on two devices:
    every variant's metrics are those of its single run, to within that run's own error
    against rtol 1e-10; a variant with a negative gain is `invalid`, its batch unaffected."""
    axes = [
        radp.Grid("controller.ks", [-5.0, 150.0, 260.0]),
        radp.MonteCarlo(2, [radp.Uniform("initial.q.0", 0.2, 0.8)], seed=1),
    ]
    data = sweep_dataset(rise_arm, axes, sim=SIM)
    assert dict(data["status"].sizes) == {"ks": 3, "sample": 2}
    assert list(data["status"].values.ravel()) == ["invalid"] * 2 + ["ok"] * 4
    assert data["invalid_reason"].values[0, 0].startswith("controller.ks: must be positive")
    assert np.all(np.isnan(data["rmse"].values[0]))
    np.testing.assert_array_equal(data["ks"], [-5.0, 150.0, 260.0])
    # The draws on `sample`, drawn again by the documented rule: numpy's default_rng(seed),
    # `samples` values per parameter in the order given.
    np.testing.assert_array_equal(
        data["q_0"].values, np.random.default_rng(1).uniform(0.2, 0.8, size=2)
    )
    assert data["q_0"].dims == ("sample",) and data["q_0"].attrs["units"] == "rad"
    _, paths, values = variants(rise_arm, axes)
    got = np.stack([data["rmse"].values.ravel(), data["energy"].values.ravel()], axis=1)[2:]
    single, tight = (
        np.array([single_run(apply(rise_arm, paths, row), sim) for row in values[2:]])
        for sim in (SIM, TIGHT)
    )
    own_error = np.max(np.abs(single - tight) / np.abs(tight), axis=0)
    gap = np.max(np.abs(got - single) / np.abs(single), axis=0)
    # Lockstep's common steps differ from each run's own: agreement is at the level of the
    # solver's error, not of rounding. The variants differ by far more (a variant landing in
    # the wrong place would fail).
    assert np.all(gap <= 10 * own_error), (gap, own_error)
    spread = np.min(np.abs(np.diff(np.sort(single, axis=0), axis=0)) / np.abs(single[1:]), axis=0)
    assert np.all(spread > 100 * (gap + 10 * own_error)), spread


def test_sensitivities_of_nonlinear_leaves_agree_with_central_differences(rise_arm, single_run):
    """d(metric)/d(value) by forward mode through `LeafPath.set`, for leaves entering the loop
    nonlinearly: the width of the smooth sign (`tanh(s / width)`) and an inertia parameter of
    the true plant (through `M^-1`), against central differences of single runs."""
    axes = [
        radp.Grid("controller.sign_width", [0.05]),
        radp.Grid("plant.zeta.0", [5.0]),
    ]
    data = sweep_dataset(rise_arm, axes, sim=TIGHT, sensitivities=True)
    assert list(data["parameter"].values) == ["sign_width", "zeta_0"]
    _, paths, _ = variants(rise_arm, axes)

    def run(width, zeta0):
        return single_run(apply(rise_arm, paths, np.array([width, zeta0])), TIGHT)

    fd_width = (run(0.05 + 1e-4, 5.0) - run(0.05 - 1e-4, 5.0)) / 2e-4
    fd_zeta = (run(0.05, 5.0 + 1e-3) - run(0.05, 5.0 - 1e-3)) / 2e-3
    # Measured: agreement to 4e-7 (width) and 1e-7 (zeta.0) relative.
    for k, fd in enumerate((fd_width, fd_zeta)):
        ad = np.array([data["d_rmse"].values[0, 0, k], data["d_energy"].values[0, 0, k]])
        np.testing.assert_allclose(ad, fd, rtol=1e-5)
    # The width moves the metrics little (elasticity ~2e-6, far above the differences' noise),
    # the inertia a lot (3e-2 for the energy).
    base = run(0.05, 5.0)
    assert np.all(fd_width != 0) and np.all(np.abs(fd_zeta) * 5.0 > 1e-3 * np.abs(base))


def test_sweep_results_record_the_software_that_produced_them(grid_sweep):
    import importlib.metadata

    _, data = grid_sweep
    assert data.attrs["provenance_diffrax_version"] == importlib.metadata.version("diffrax")
    assert data.attrs["provenance_device_platform"] == jax.devices()[0].platform
    assert data.attrs["Conventions"] == "CF-1.10"


# --- A non-default settle fraction, a failing variant in a lockstep batch, t0 != 0 ------------

OBSERVED_SIM = SimulationSettings(
    t0=0.5, t1=1.5, rtol=1e-9, atol=1e-9, sample_dt=0.01, output_dt=0.5, max_steps=4096
)
SETTLE = radp.MetricSettings(settle_fraction=0.2)
OBSERVED_HEALTHY = (0.1, 0.4)  # x0 below 1: x decays (f = x^2 - x)
# f(x0) = x0^2 - x0 is finite, so the variant passes the plant's check at its initial state
# (from 1e200 it is infinite there: invalid before any step), and x^2 overflows within its
# first steps: the lockstep batch drops the variant as non-finite and finishes the others ok.
# (A variant that escapes to infinity gradually, as from x0 = 3, takes the common step to the
# step limit first, failing the whole batch.)
OBSERVED_OVERFLOWING = 1e150


@pytest.fixture(scope="module")
def observed_sweeps():
    """Sweeps of `initial` over `_nondegenerate.observed_regulator`, all on one device (one
    batch): in lockstep with an overflowing variant, independent with the same variants, and in
    lockstep with healthy ones only. The three share two compiled engines."""
    loop = _nondegenerate.observed_regulator()
    one = jax.local_devices()[:1]

    def run(values, stepping):
        axes = [radp.Grid("initial", values, name="x0")]
        return sweep_dataset(loop, axes, sim=OBSERVED_SIM, metrics=SETTLE, stepping=stepping,
                          devices=one)  # fmt: skip

    return SimpleNamespace(
        failing=run((*OBSERVED_HEALTHY, OBSERVED_OVERFLOWING), "lockstep"),
        independent=run((*OBSERVED_HEALTHY, OBSERVED_OVERFLOWING), "independent"),
        healthy=run((*OBSERVED_HEALTHY, 0.25), "lockstep"),
    )


def test_the_observer_convergence_time_of_a_sweep_uses_its_settle_fraction(observed_sweeps):
    """The estimation error is `d exp(-H (t - t0))` whatever `x` does (`H = 6`): it is at
    most 20 % of its initial value from the first sample at or after `t0 + ln(5) / 6`, in
    every healthy variant of every sweep (at the default fraction, 1 %, it would be later)."""
    expected = _nondegenerate.first_sample_at_or_below(
        SETTLE.settle_fraction, _nondegenerate.regulator_rate(), OBSERVED_SIM.t0, 0.01
    )
    for data in (observed_sweeps.failing, observed_sweeps.independent, observed_sweeps.healthy):
        times = data["observer_convergence_time"].sel(x0=list(OBSERVED_HEALTHY)).values
        np.testing.assert_allclose(times, expected, atol=1e-12)


def test_a_lockstep_batch_with_a_failing_variant_is_rerun_on_independent_steps(observed_sweeps):
    """A batch in which any variant is not ok is kept only from the per-variant solves: the
    lockstep sweep with the overflowing variant equals the independent sweep bit for bit, its
    status included. Lockstep steps alone would not give that: the steps and values of the
    healthy variants in a healthy lockstep batch differ from their own."""
    failing, independent = observed_sweeps.failing, observed_sweeps.independent
    assert list(failing["status"].values[:2]) == ["ok", "ok"]
    assert failing["status"].values[2] != "ok"
    for name in ("status", "num_steps", "rmse", "energy", "observer_convergence_time"):
        np.testing.assert_array_equal(failing[name].values, independent[name].values, name)
    healthy = observed_sweeps.healthy.sel(x0=list(OBSERVED_HEALTHY))
    own = independent.sel(x0=list(OBSERVED_HEALTHY))
    assert not np.array_equal(healthy["num_steps"].values, own["num_steps"].values)
    assert not np.array_equal(healthy["energy"].values, own["energy"].values)


def test_one_block_of_a_chunked_sweep_keeps_its_variants_states():
    """`chunk_size = 2`, `block = 1` of four healthy variants, on forward Euler's fixed steps
    (the cheapest compile): the block holds the last two, with their states kept every
    `decimate` output steps from `t0`; there the observer's estimate is `d (1 - (1 - H
    dt)^k)` (the Euler recursion of `e' = -H e`), so `y = Delta_hat - scale L x` is that
    minus `3 x`, and the estimation error first falls to 20 % at step 5 (0.7^5 = 0.168)."""
    loop = _nondegenerate.observed_regulator()
    values = (*OBSERVED_HEALTHY, 0.25, 0.3)
    euler = SimulationSettings(t0=0.5, t1=1.5, solver="euler", adaptive=False, dt=0.05,
                               sample_dt=0.05, output_dt=0.5)  # fmt: skip
    data = sweep_dataset(loop, [radp.Grid("initial", values, name="x0")], sim=euler,
                      metrics=SETTLE, stepping="independent", chunk_size=2, block=1,
                      trajectories=True, decimate=1, devices=jax.local_devices()[:1])  # fmt: skip
    np.testing.assert_array_equal(data["x0"].values, [0.25, 0.3])
    np.testing.assert_allclose(data["time"].values, [0.5, 1.0, 1.5], atol=1e-14)
    steps = np.round((data["time"].values - euler.t0) / euler.dt)
    estimate = _nondegenerate.REGULATOR_D * (
        1 - (1 - _nondegenerate.regulator_rate() * 0.05) ** steps
    )
    x = data["trajectory.plant"].values[..., 0]
    y = data["trajectory.observer.y"].values[..., 0]
    np.testing.assert_allclose(y + _nondegenerate.REGULATOR_SCALE * x, [estimate] * 2, atol=1e-14)
    np.testing.assert_allclose(x[:, 0], [0.25, 0.3], atol=1e-15)
    np.testing.assert_allclose(data["observer_convergence_time"].values, 0.5 + 5 * 0.05, atol=1e-12)
    assert list(data["status"].values) == ["ok", "ok"]


@pytest.mark.parametrize("values", [[150.0, 210.0], [150.0, 210.0, 260.0, 300.0]])
def test_a_sweep_of_one_chunk_says_as_each_device_finishes(values, tmp_path, monkeypatch):
    """In chunks of 2 on the two host devices: a sweep of one chunk prints a line within it as
    each device's share finishes; with two chunks, the chunks' own progress lines say enough
    and nothing is printed within them. (The engine is replaced by the results' placeholders.)"""
    from robust_adp import phases as _phases
    from robust_adp.app.sweep import _tasks
    from robust_adp.sweep import _sweep

    planned = []

    def block(plan, number, devices=None):
        planned.append(plan)
        return _sweep.run_block(plan, number, devices)

    def piece(loop, paths, values, options):
        return _sweep.placeholder_results(planned[-1], len(values))

    monkeypatch.setattr(_tasks, "run_block", block)
    monkeypatch.setattr(_sweep, "_run_piece", piece)
    spec = write_spec(
        tmp_path,
        f'base = "{ARM.as_posix()}"\nname = "notes"\nset = ["sim.t1=0.2"]\nchunk_size = 2\n'
        f'[[axis]]\npath = "controller.ks"\nvalues = {values}\n',
    )
    lines = []
    with _phases.recording(lines.append):
        result = run_sweep(spec, tmp_path / "out", echo=lambda m: None)
    assert result["status"].size == len(values)
    within = [line.split("]", 1)[1] for line in lines if "devices done" in line]
    if len(values) == 2:
        assert within == [
            "   1 of 2 devices done (1 variant)",
            "   2 of 2 devices done (1 variant)",
        ]
    else:
        assert within == []


def test_a_spec_draws_each_bases_variants_once(tmp_path, monkeypatch):
    """Reading and checking a spec draws each base's table of variants once (the plan's),
    and the invalid-variant check reads that same table."""
    import robust_adp._axes
    from robust_adp.app.sweep import _spec, _tasks
    from robust_adp.sweep import _sweep

    drawn = []
    real = robust_adp._axes.variants

    def counted(loop, axes):
        drawn.append(len(axes))
        return real(loop, axes)

    for module in (_sweep, _spec, _tasks):
        if hasattr(module, "variants"):
            monkeypatch.setattr(module, "variants", counted)
    spec = tmp_path / "bases.toml"
    spec.write_text(
        f'name = "bases"\n[base]\na = "{ARM.as_posix()}"\nb = "{ARM.as_posix()}"\n'
        "[monte_carlo]\nsamples = 3\nseed = 1\n"
        '[[monte_carlo.param]]\npath = "controller.ks"\nuniform = [10.0, 20.0]\n'
    )
    prepared = _tasks.prepare(spec)
    assert drawn == [1, 1]
    for plan in prepared.plans.values():
        assert plan.grid.values.shape == (3, 1)


def test_the_command_lines_set_is_applied_after_the_specs(tmp_path):
    """A spec sets `sim.t1 = 0.3`; `--set sim.t1=0.2` (the overrides) is applied after it and
    wins, as on every other command."""
    spec = tmp_path / "s.toml"
    spec.write_text(
        f'name = "s"\nbase = "{ARM.as_posix()}"\nset = ["sim.t1=0.3"]\n'
        '[[axis]]\npath = "controller.ks"\nvalues = [150.0]\n'
    )
    assert read_spec(spec)[1]["base"].sim.t1 == 0.3
    assert read_spec(spec, ["sim.t1=0.2"])[1]["base"].sim.t1 == 0.2
