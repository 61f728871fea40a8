"""The `robust-adp` command line: one short end-to-end run, and every bad config exiting 2.

The end-to-end run (0.5 s of the arm study, ~10 s with compilation) happens once per module;
several tests assert on its run directory.
"""

import json
import math
import os
import pathlib
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import xarray as xr
from click.testing import CliRunner

from robust_adp.app.cli import main
from robust_adp.app.config import ConfigError, load_config

from .test_config import BAD_FILES, BAD_OVERRIDE_PARAMS, write_bad_file

T1 = 0.5
FIGURES = ("tracking.png", "errors.png", "estimate.png", "actor_weights.png", "critic_weights.png")
REQUIRED_METRICS = (
    "rmse",
    "energy",
    "critic_weight_error",
    "actor_weight_error",
    "final_critic_weights",
    "final_actor_weights",
    "t_final",
    "solver",
    "status",
)


def invoke(args):
    # The CLI points JAX's persistent compilation cache at ~/.cache unless told otherwise;
    # keep the tests hermetic (and that global JAX setting unchanged) with an empty value.
    return CliRunner().invoke(main, args, env={"ROBUST_ADP_CACHE": ""})


@pytest.fixture(scope="module")
def arm_run(configs_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "run"
    args = ["run", str(configs_dir / "arm_rise.toml"), "--set", f"sim.t1={T1}"]
    result = invoke(args + ["--out", str(out), "--quiet"])
    return result, out


def test_run_exits_zero(arm_run):
    result, _ = arm_run
    assert result.exception is None, result.exc_info
    assert result.exit_code == 0, result.output
    assert result.stderr == ""
    assert "status ok" in result.stdout
    assert "wrote" in result.stdout


def test_run_writes_every_file(arm_run):
    _, out = arm_run
    names = {p.name for p in out.iterdir()}
    assert {"config.toml", "metrics.json", "trajectory.nc", *FIGURES} <= names
    assert not any(name.endswith(".partial") for name in names)
    for figure in FIGURES:
        assert (out / figure).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", figure


def test_run_metrics(arm_run):
    _, out = arm_run
    metrics = json.loads((out / "metrics.json").read_text())
    missing = [key for key in REQUIRED_METRICS if key not in metrics]
    assert not missing
    assert metrics["status"] == "ok"
    assert metrics["t_final"] == T1
    assert "tsit5" in metrics["solver"]
    for key in ("rmse", "energy", "critic_weight_error", "actor_weight_error"):
        assert isinstance(metrics[key], float) and math.isfinite(metrics[key]), key
        assert metrics[key] > 0, key
    for key in ("final_critic_weights", "final_actor_weights"):
        weights = np.asarray(metrics[key], dtype=float)
        assert weights.shape == (8,) and np.all(np.isfinite(weights)), key
    ideal = np.asarray(metrics["ideal_weights"])
    np.testing.assert_allclose(
        metrics["critic_weight_error"],
        np.linalg.norm(np.asarray(metrics["final_critic_weights"]) - ideal),
        rtol=1e-12,
    )
    assert metrics["num_samples"] == round(T1 / metrics["sample_dt"]) + 1


def test_the_result_line_gives_every_scalar_with_its_unit(arm_run):
    """The arm's joints are revolute: its tracking error is in rad, its input in N m, and
    the weights (of a value function in the cost's units) are dimensionless."""
    result, out = arm_run
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["units"] == {
        "rmse": "rad",
        "energy": "N m",
        "critic_weight_error": "1",
        "actor_weight_error": "1",
    }
    (line,) = [line for line in result.stdout.splitlines() if line.startswith("status")]
    assert line == (
        f"status ok  RMSE {metrics['rmse']:.5g} [rad]  E_T {metrics['energy']:.5g} [N m]  "
        f"CE critic {metrics['critic_weight_error']:.4g} [-]  "
        f"CE actor {metrics['actor_weight_error']:.4g} [-]"
    )


NETCDF_CHECK = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    import xarray as xr
    with xr.open_dataset(sys.argv[1], engine="h5netcdf") as ds:
        out = {
            "variables": sorted(ds.data_vars),
            "time": [float(ds.time[0]), float(ds.time[-1]), int(ds.time.size)],
            "sample_time": [
                float(ds.sample_time[0]), float(ds.sample_time[-1]), int(ds.sample_time.size)
            ],
            "q_shape": list(ds["state.plant.q"].shape),
            "finite": bool(np.isfinite(ds["state.plant.q"]).all()),
            "rmse": float(
                np.sqrt(
                    (ds["sample.tracking_error"] ** 2)
                    .sum(ds["sample.tracking_error"].dims[1])
                    .mean("sample_time")
                )
            ),
            "metrics": json.loads(ds.attrs["metrics"]),
            "robust_adp_imported": any(m.startswith("robust_adp") for m in sys.modules),
        }
    print(json.dumps(out))
    """
)


def test_run_netcdf_opens_without_robust_adp(arm_run):
    _, out = arm_run
    proc = subprocess.run(
        [sys.executable, "-c", NETCDF_CHECK, str(out / "trajectory.nc")],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=out,  # not the repository, so nothing there can be imported by accident
    )
    assert proc.returncode == 0, proc.stderr
    info = json.loads(proc.stdout)
    assert not info["robust_adp_imported"]
    for name in ("state.plant.q", "signals.plant_input", "sample.tracking_error"):
        assert name in info["variables"], name
    t0, t1, n = info["time"]
    assert (t0, n) == (0.0, 51) and t1 == pytest.approx(T1, abs=1e-12)
    s0, s1, m = info["sample_time"]
    assert (s0, m) == (0.0, 501) and s1 == pytest.approx(T1, abs=1e-12)
    assert info["q_shape"] == [51, 2] and info["finite"]
    metrics = json.loads((out / "metrics.json").read_text())
    assert info["rmse"] == pytest.approx(metrics["rmse"], rel=1e-12)
    assert info["metrics"]["rmse"] == metrics["rmse"]


def test_run_resolved_config_reloads(arm_run, configs_dir):
    _, out = arm_run
    text = (out / "config.toml").read_text()
    assert "extends" not in text
    resolved = load_config(out / "config.toml")
    assert resolved.raw == load_config(configs_dir / "arm_rise.toml", [f"sim.t1={T1}"]).raw
    assert resolved.sim.t1 == T1
    assert resolved.raw != load_config(configs_dir / "arm_rise.toml").raw


def test_run_no_figures(configs_dir, tmp_path, arm_run):
    # Same config and t1 as the module run (after it), so the jitted simulation is reused.
    out = tmp_path / "bare"
    args = ["run", str(configs_dir / "arm_rise.toml"), "--set", f"sim.t1={T1}"]
    result = invoke(args + ["--out", str(out), "--quiet", "--no-figures"])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in out.iterdir()) == ["config.toml", "metrics.json", "trajectory.nc"]
    metrics = json.loads((out / "metrics.json").read_text())
    first = json.loads((arm_run[1] / "metrics.json").read_text())
    assert metrics["rmse"] == first["rmse"]  # deterministic
    assert metrics["final_critic_weights"] == first["final_critic_weights"]


def _saved_samples(out):
    import xarray as xr

    with xr.open_dataset(out / "trajectory.nc", engine="h5netcdf") as ds:
        return ds["sample.tracking_error"].values, ds["sample.plant_input"].values


def test_run_metrics_are_those_of_the_saved_samples(arm_run):
    """RMSE (3.44) and E_T (3.45) of metrics.json, recomputed with NumPy from trajectory.nc."""
    _, out = arm_run
    metrics = json.loads((out / "metrics.json").read_text())
    error, plant_input = _saved_samples(out)
    assert error.shape == (metrics["num_samples"], 2) and plant_input.shape[1] == 2
    assert metrics["rmse"] == pytest.approx(np.sqrt(np.mean(np.sum(error**2, axis=1))), rel=1e-12)
    assert metrics["energy"] == pytest.approx(np.sum(np.abs(plant_input)), rel=1e-12)


def test_run_rmse_over_chosen_error_components(configs_dir, tmp_path, arm_run):
    # Same loop and t1 as the module run, so the jitted simulation is reused.
    out = tmp_path / "second"
    args = ["run", str(configs_dir / "arm_rise.toml"), "--set", f"sim.t1={T1}"]
    args += ["--set", "metrics.error_components=[1]"]
    result = invoke(args + ["--out", str(out), "--quiet", "--no-figures"])
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["rmse_error_components"] == [1]
    error, plant_input = _saved_samples(out)
    assert metrics["rmse"] == pytest.approx(np.sqrt(np.mean(error[:, 1] ** 2)), rel=1e-12)
    assert metrics["energy"] == pytest.approx(np.sum(np.abs(plant_input)), rel=1e-12)
    first = json.loads((arm_run[1] / "metrics.json").read_text())
    assert metrics["rmse"] < first["rmse"]


# --- bad configs through the CLI ----------------------------------------------------------


def assert_clean_failure(result, expected_message):
    assert result.exit_code == 2, (result.exit_code, result.output, result.exc_info)
    assert isinstance(result.exception, SystemExit), result.exc_info
    assert result.stdout == ""
    assert "Traceback" not in result.output
    assert result.stderr.endswith("\n")
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("error: ")
    assert lines[0] == f"error: {expected_message}"


def expected_error(path, overrides=()):
    with pytest.raises(ConfigError) as info:
        load_config(path, list(overrides))
    return str(info.value)


@pytest.mark.parametrize("file, overrides, key, mentions", BAD_OVERRIDE_PARAMS)
def test_cli_bad_override_exits_2(configs_dir, tmp_path, file, overrides, key, mentions):
    path = configs_dir / file
    args = ["run", str(path)]
    for item in overrides:
        args += ["--set", item]
    result = invoke(args + ["--out", str(tmp_path / "out"), "--quiet"])
    assert_clean_failure(result, expected_error(path, overrides))
    assert result.stderr.startswith(f"error: {key}")
    assert not (tmp_path / "out").exists()  # nothing written for a bad config


@pytest.mark.parametrize("case", BAD_FILES)
def test_cli_bad_file_exits_2(tmp_path, case):
    path, key = write_bad_file(case, tmp_path)
    result = invoke(["run", str(path), "--out", str(tmp_path / "out"), "--quiet"])
    assert_clean_failure(result, expected_error(path))
    assert result.stderr.startswith(f"error: {key}")
    assert not (tmp_path / "out").exists()


def test_real_process_bad_config_exits_2(configs_dir, tmp_path):
    """The real interpreter, not CliRunner: exit status 2 and no traceback on stderr."""
    proc = subprocess.run(
        [sys.executable, "-m", "robust_adp.app.cli", "run", str(configs_dir / "arm_rise.toml")]
        + ["--set", "learner.kc=-1", "--out", str(tmp_path / "out")],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "ROBUST_ADP_CACHE": ""},
    )
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == ""
    assert proc.stderr == "error: learner.kc: must be positive, got -1.\n"


def test_kinds_lists_a_table_and_refuses_an_unknown_one():
    result = invoke(["kinds", "controller"])
    assert result.exit_code == 0, result.output
    assert "[controller]" in result.output and "kind = 'tv_rise'" in result.output
    assert "    ks0: a number or an array" in result.output
    # Under each key, what it means, as the Module's docstring says it.
    lines = result.output.splitlines()
    assert lines[lines.index("    kp: a number or an array") + 1] == (
        "        proportional gain (N m / rad)."
    )
    bad = invoke(["kinds", "controler"])
    assert bad.exit_code == 2
    assert bad.stderr.startswith("error: table: unknown 'controler'")


def test_restarted_sweep_does_not_import_from_the_working_directory(tmp_path):
    """`robust-adp sweep` restarts itself to split the CPU into devices; the restarted
    interpreter must not take `robust_adp/` (or `xarray.py`) from the working directory."""
    decoy = tmp_path / "robust_adp"
    decoy.mkdir()
    marker = tmp_path / "decoy-ran"
    (decoy / "__init__.py").write_text("")
    (decoy / "cli.py").write_text(f"open({str(marker)!r}, 'w').close()\n")
    (tmp_path / "xarray.py").write_text(f"open({str(marker)!r}, 'w').close()\n")
    script = pathlib.Path(sys.executable).parent / "robust-adp"
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}  # forces the restart
    proc = subprocess.run(
        [str(script), "sweep", "missing.toml", "--out", str(tmp_path / "out")],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
        env={**env, "ROBUST_ADP_CACHE": ""},
    )
    assert not marker.exists(), "a module from the working directory was imported"
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith("error: "), proc.stderr


def test_version():
    result = invoke(["--version"])
    assert result.exit_code == 0
    assert "0.1.0" in result.output


@pytest.mark.slow
@pytest.mark.ci
def test_reproduce(request, configs_dir, tmp_path):
    """All six thesis configs (four arm runs of 35 s, two vessel runs of 31.42 s; ~1-2 min)."""
    out = tmp_path / "reproduce"
    result = invoke(["reproduce", "--configs", str(configs_dir), "--out", str(out), "--quiet"])
    assert result.exit_code == 0, result.output
    assert (out / "table.txt").is_file() and (out / "table.json").is_file()
    rows = json.loads((out / "table.json").read_text())
    arm = ("rise", "tv_rise", "rise_printed", "tv_rise_printed")
    vessel = ("vessel_no_ndo", "vessel_ndo")
    assert {row["run"] for row in rows} == set(arm + vessel) | {"ndo vs no_ndo"}
    assert {row["study"] for row in rows} == {"ch3_arm", "ch4_vessel"}
    for run, t_final in [(r, 35.0) for r in arm] + [(r, 31.42) for r in vessel]:
        metrics = json.loads((out / run / "metrics.json").read_text())
        assert metrics["status"] == "ok" and metrics["t_final"] == t_final
        assert all(math.isfinite(metrics[k]) for k in ("rmse", "energy"))
    assert (out / "rmse_vs_length.png").is_file()
    assert (out / "vessel_ndo" / "path.png").is_file()
    for row in rows:
        assert math.isfinite(row["ours"])
    # Regression reference: this table from the shipped configs at commit f4d9573, to six
    # digits. A change of the numerics that moves any entry beyond 4 significant digits must
    # be explained in CHANGELOG.md and this file updated with it.
    reference = json.loads(
        (pathlib.Path(__file__).parent / "data" / "reproduce_table.json").read_text()
    )
    assert [(r["run"], r["quantity"]) for r in rows] == [
        (r["run"], r["quantity"]) for r in reference
    ]
    for row, expected in zip(rows, reference, strict=True):
        assert row["ours"] == pytest.approx(expected["ours"], rel=5e-5), row


def test_cached_run_in_a_new_process_skips_tracing(configs_dir, tmp_path):
    """With `ROBUST_ADP_CACHE` set, a second process loads the traced solve and metrics
    (`hit`) instead of tracing them; a gain changed with --set reuses them (gains are traced
    arrays) and gives exactly what an uncached run with that gain gives."""

    def run_process(cache, out, *overrides):
        sets = [a for o in ("sim.t1=0.3", *overrides) for a in ("--set", o)]
        args = ["run", str(configs_dir / "arm_rise.toml"), *sets, "--no-figures", "--quiet"]
        proc = subprocess.run(
            [sys.executable, "-m", "robust_adp.app.cli", *args, "--out", str(out)],
            capture_output=True,
            text=True,
            timeout=300,
            env={**os.environ, "ROBUST_ADP_CACHE": cache},
        )
        assert proc.returncode == 0, proc.stderr
        return json.loads((out / "metrics.json").read_text())

    cache = str(tmp_path / "cache")
    first = run_process(cache, tmp_path / "first")
    again = run_process(cache, tmp_path / "again", "learner.kc=400")
    plain = run_process("", tmp_path / "plain", "learner.kc=400")
    # One compiled function: the solve with its signals and metrics.
    assert first["executable_cache"] == {"solve": "stored"}
    assert again["executable_cache"] == {"solve": "hit"}
    assert plain["executable_cache"] == {"solve": "off"}
    for key in ("rmse", "energy", "final_critic_weights", "final_actor_weights", "num_steps"):
        assert again[key] == plain[key], key
    assert again["final_critic_weights"] != first["final_critic_weights"]


def test_run_records_the_software_that_produced_it(arm_run):
    """metrics.json (and the trajectory's attributes, which hold the metrics) name the
    versions of the packages that computed the run, and the device."""
    import importlib.metadata

    import jax

    _, out = arm_run
    record = json.loads((out / "metrics.json").read_text())["provenance"]
    for package in ("robust-adp", "jax", "jaxlib", "diffrax", "equinox", "optax", "numpy"):
        assert record["versions"][package] == importlib.metadata.version(package), package
    assert record["device"]["kind"] == jax.devices()[0].device_kind


def test_a_run_shows_its_phases_as_they_happen_and_sums_them_up(tmp_path):
    """On stderr, one line as each phase begins, with the time since the process started
    (the loading is summed up in the first: a bad config's error stays the only line); the
    last stdout line gives the process's wall time and its phases (--quiet keeps stderr
    empty: `test_run_exits_zero`)."""
    import re
    import sys

    from . import _pendulum

    config = _pendulum.write(tmp_path / "user")
    out = tmp_path / "run"
    try:
        result = invoke(["run", str(config), "--no-figures", "--out", str(out)])
    finally:
        from robust_adp.app.config._plugins import PLUGIN_PREFIX

        sys.modules.pop(PLUGIN_PREFIX + "pendulum", None)
    assert result.exit_code == 0, result.output
    lines = result.stderr.splitlines()
    pattern = re.compile(r"^\[ *(\d+\.\d) s\] (\w+)")
    phases = [pattern.match(line).group(2) for line in lines]
    assert phases == ["tracing", "compiling", "simulating", "writing"], lines
    assert lines[2].endswith("simulating 0.2 s") and lines[3].endswith(f"writing {out}")
    times = [float(pattern.match(line).group(1)) for line in lines]
    assert times == sorted(times) and times[0] > 0
    wrote = result.stdout.splitlines()[-1]
    match = re.fullmatch(rf"wrote {re.escape(str(out))} \((\d+\.\d) s: (.*)\)", wrote)
    assert match, wrote
    parts = dict(p.rsplit(" ", 2)[:2] for p in match.group(2).split(", "))
    assert list(parts)[:3] == ["start-up", "loading", "tracing"]
    assert {"compiling", "simulating", "writing"} <= set(parts)
    # The phases add up to the wall time (each rounded to 0.1 s).
    total = sum(float(v) for v in parts.values())
    assert abs(total - float(match.group(1))) <= 0.05 * len(parts) + 0.1
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["process_phases_s"]) >= {"start-up", "loading", "tracing", "compiling"}


# --- One-line messages: a file as --out, a spec as a config, Ctrl-C after a finished sweep ---


def _one_line(result, start: str) -> str:
    from .test_outputs import one_line

    return one_line(result, start)


def test_an_out_that_is_a_file_is_one_line(tmp_path, monkeypatch):
    """`compare --out FILE`: one `error:` line, not click's usage block (the other commands
    are in the bad-input corpus, `tests/test_bad_inputs.py`, OUT)."""
    import robust_adp.app._run

    monkeypatch.setattr(robust_adp.app._run, "run_config", lambda *a, **k: pytest.fail("ran"))
    arm = str(pathlib.Path(__file__).parent.parent / "configs" / "arm_rise.toml")
    out = tmp_path / "a-file"
    out.write_text("mine")
    result = invoke(["compare", arm, "--out", str(out)])
    assert result.exit_code == 2, result.output
    assert _one_line(result, "error: ") == f"error: --out {out}: {out} is not a directory"
    assert out.read_text() == "mine"


def test_a_directory_named_as_a_netcdf_file_is_one_line(tmp_path):
    from .test_outputs import SWEEP, fake_sweep_dir

    (tmp_path / "sweep.toml").write_text(SWEEP)
    (tmp_path / "results.nc").mkdir()
    result = invoke(["sweep", str(tmp_path / "sweep.toml"), "--out", str(tmp_path / "results.nc")])
    assert result.exit_code == 2, result.output
    assert _one_line(result, "error: --out ").endswith(
        "results.nc: is a directory (a path ending in .nc names a netCDF file)"
    )
    result = invoke(
        ["export", str(fake_sweep_dir(tmp_path / "swept")), str(tmp_path / "results.nc")]
    )
    assert result.exit_code == 2, result.output
    assert _one_line(result, "error: NETCDF ").endswith(
        "results.nc: is a directory, not a netCDF file"
    )


@pytest.mark.parametrize("command", ["run", "compare"])
@pytest.mark.parametrize("kind", ["sweep", "tuning"])
def test_a_spec_given_as_a_config_names_the_command_that_runs_it(command, kind, tmp_path):
    from .test_outputs import SWEEP, TUNE, fake_sweep_dir

    spec = tmp_path / "spec.toml"
    spec.write_text(SWEEP if kind == "sweep" else TUNE)
    result = invoke([command, str(spec), "--out", str(tmp_path / "out")])
    assert result.exit_code == 2, result.output
    runner = "sweep" if kind == "sweep" else "tune"
    assert _one_line(result, "error: ") == (
        f"error: {spec}: is a {kind} spec, not a config; run it with robust-adp {runner} {spec}"
    )
    assert not (tmp_path / "out").exists()
    if command == "run":
        # Into the directory the spec's own sweep wrote: still the spec's line, not the
        # directory's, and the directory as it was.
        swept = fake_sweep_dir(tmp_path / "swept")
        before = sorted(p.relative_to(swept) for p in swept.rglob("*"))
        result = invoke([command, str(spec), "--out", str(swept)])
        assert result.exit_code == 2, result.output
        assert _one_line(result, "error: ").startswith(f"error: {spec}: is a {kind} spec")
        assert sorted(p.relative_to(swept) for p in swept.rglob("*")) == before


class _CtrlCOnReading(dict):
    """A sweep's results whose first read is interrupted by Ctrl-C."""

    def __getitem__(self, key):
        raise KeyboardInterrupt


@pytest.mark.parametrize("netcdf", [False, True])
def test_ctrl_c_after_a_sweep_has_finished_says_its_results_are_complete(
    netcdf, tmp_path, monkeypatch
):
    """The Ctrl-C lands after the store is complete (while the status counts are printed, or
    while the netCDF file is written): exit status 130 and one line that says so."""
    import importlib

    from robust_adp.app.sweep import _chunks, _tasks

    from .test_outputs import SWEEP, fake_run_block, without_phases

    sweeps = importlib.import_module("robust_adp.app.sweep")  # where the command finds it

    monkeypatch.setattr(_tasks, "run_block", fake_run_block)
    monkeypatch.setattr(_chunks, "run_task", _tasks.run_task)
    real = sweeps.run_sweep

    def finished(*args, **kwargs):
        assert real(*args, **kwargs) is not None  # every chunk done, the store complete
        return _CtrlCOnReading()

    monkeypatch.setattr(sweeps, "run_sweep", finished)

    def interrupted_export(source, path):
        raise KeyboardInterrupt

    monkeypatch.setattr(sweeps, "export", interrupted_export)
    (tmp_path / "sweep.toml").write_text(SWEEP)
    out = tmp_path / ("results.nc" if netcdf else "out")
    result = invoke(["sweep", str(tmp_path / "sweep.toml"), "--out", str(out)])
    assert result.exit_code == 130, result.output
    (line,) = without_phases(result.stderr)
    store = (out.with_suffix(".sweep") if netcdf else out) / "results.zarr"
    expected = f"interrupted: the sweep had finished: {store} holds every variant"
    if netcdf:
        expected += f"; {out} not written (robust-adp export writes it)"
    assert line == expected
    assert xr.open_zarr(store)["status"].values.tolist() == ["ok", "ok"]


def test_a_ctrl_c_in_the_teardown_after_a_command_keeps_its_exit_status():
    """Once a command has finished, a Ctrl-C during the interpreter's teardown is ignored:
    the exit status stays the command's (0), not 130 without a word."""
    script = textwrap.dedent(
        """
        import os, signal, sys, time
        from robust_adp.app.cli import main
        # Python's own Ctrl-C, whatever the parent process left (an ignored SIGINT is inherited).
        signal.signal(signal.SIGINT, signal.default_int_handler)
        sys.argv = ["robust-adp", "kinds", "sim"]
        try:
            main()
        finally:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.2)
            print("still running")
        """
    )
    proc = subprocess.run(
        [sys.executable, "-c", script],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "ROBUST_ADP_CACHE": ""},
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.rstrip().endswith("still running")
    assert proc.stderr == ""


# The arm of arm_rise.toml held at rest under RISE alone, its exact sgn (sign_width = 0)
# chattering once s is near zero.
AT_REST = [
    'learner="none"',
    'probing="none"',
    'disturbance="zero"',
    "reference.generator=[[0.0, 0.0], [0.0, 0.0]]",
    "reference.initial=[0.3, 0.2]",
    "initial.q=[0.3, 0.2]",
    "initial.dq=[0.0, 0.0]",
]


def test_a_run_that_rejects_most_of_its_steps_gets_a_hint(configs_dir, tmp_path):
    out = tmp_path / "run"
    sets = [item for value in [*AT_REST, "sim.t1=0.3"] for item in ("--set", value)]
    result = invoke(
        ["run", str(configs_dir / "arm_rise.toml"), *sets, "--no-figures", "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    steps, rejected = metrics["num_steps"], metrics["num_rejected_steps"]
    assert rejected > 0.5 * steps  # measured: 73 % over 0.5 s
    notes = [line for line in result.stdout.splitlines() if line.startswith("note: ")]
    assert notes == [
        f"note: {round(100 * rejected / steps)} % of the solver's {steps} steps were rejected: "
        "the step size chatters on the exact sgn of the controller (sign_width = 0); set "
        "controller.sign_width > 0 (a smoothed sgn, tanh(s / width)), or take fixed steps "
        "(sim.adaptive = false with a small sim.dt)"
    ]


def test_the_rejected_steps_hint_names_sign_width_only_where_it_is_zero(configs_dir):
    from robust_adp.app._run_summary import rejected_note

    rise = load_config(configs_dir / "arm_rise.toml").loop
    smooth = load_config(configs_dir / "arm_rise.toml", ["controller.sign_width=0.05"]).loop
    pd = load_config(configs_dir / "arm_pd.toml").loop
    assert rejected_note({"num_steps": 100, "num_rejected_steps": 50}, rise) is None
    assert "sign_width = 0" in rejected_note({"num_steps": 100, "num_rejected_steps": 51}, rise)
    for loop in (smooth, pd):
        note = rejected_note({"num_steps": 100, "num_rejected_steps": 70}, loop)
        assert note.startswith("70 % of the solver's 100 steps were rejected")
        assert "a discontinuity in the loop" in note and "sign_width" not in note


# --- The reproduce table's verdicts and compare's own directories --------------------------


def test_the_reproduce_verdict_is_relative_to_the_thesis_value():
    """Within 5 % of the thesis's value reproduces: against 1.0, 1.049 and 0.951 do, 0.94 does
    not."""
    from robust_adp.app._reproduce import arm_rows

    thesis = {"rmse": 1.0, "energy": 1.0, "ce": 1.0}

    def verdicts(rmse):
        metrics = {
            "rmse": rmse,
            "energy": 1.0,
            "critic_weight_error": 1.0,
            "actor_weight_error": 1.0,
        }
        return arm_rows("rise", metrics, thesis)[0]["reproduces"]

    assert [verdicts(x) for x in (1.049, 0.951, 0.94)] == ["yes", "yes", "NO"]
    # Relative to the thesis's 1.0, not to ours: 0.952 is 4.8 % below (yes), while against
    # our own value |1 - 0.952| / 0.952 = 5.04 % would say NO.
    assert verdicts(0.952) == "yes"


def test_the_vessels_rmse_reduction_is_one_minus_the_ndos_rmse_over_the_baselines():
    from robust_adp.app._reproduce import vessel_rows

    rows = vessel_rows({"rmse": 2.4}, {"rmse": 0.8, "observer_convergence_time": 0.5}, "(thesis)")
    (reduction,) = [row for row in rows if row["quantity"] == "RMSE reduction"]
    assert reduction["ours"] == pytest.approx(1 - 0.8 / 2.4, rel=1e-15)
    assert reduction["reproduces"] == "yes"  # 0.667 against the thesis's 0.66


def test_compare_may_replace_its_own_earlier_directory_whatever_its_labels(tmp_path):
    """An earlier compare of other configs left run directories named after them (listed in
    its table.json): a new compare into the same --out may replace them; a directory of
    anything else is refused."""
    import json

    from robust_adp.app._compare import replace_problem

    out = tmp_path / "cmp"
    (out / "old_pd").mkdir(parents=True)
    (out / "old_pd" / "metrics.json").write_text("{}")
    (out / "table.json").write_text(json.dumps([{"run": "old_pd"}]))
    assert replace_problem(out, ["arm_rise"]) is None
    (out / "notes").mkdir()
    (out / "notes" / "mine.txt").write_text("keep")
    assert "notes" in replace_problem(out, ["arm_rise"])


def test_every_control_character_but_tab_and_newline_is_printed_as_an_escape():
    """A description with a carriage return, vertical tab or form feed would overwrite or
    break the terminal's line: printed as `\\x0d`, `\\x0b`, `\\x0c`; tab and newline stay."""
    from robust_adp.app.cli import _printable

    assert _printable("a\rb\x0bc\x0cd\x1be\x7ff\x9bg") == r"a\x0db\x0bc\x0cd\x1be\x7ff\x9bg"
    assert _printable("tab\there\nnext") == "tab\there\nnext"
