"""What the commands leave on disk: an unusable --out refused before any work, one writer per
output, whole-or-nothing run directories, atomic files, Ctrl-C exiting 130 with what it kept,
damaged inputs refused in one line.

Most tests run in-process with the simulation, sweep or tuning rollout replaced by a function
that fails the test if called (`no_work`): they check that a refusal comes first. Three start
real processes (two runs at once, a Ctrl-C) and one tunes for a few iterations (~15 s).
"""

import fcntl
import json
import os
import pathlib
import re
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from types import SimpleNamespace

import numpy as np
import pytest
import xarray as xr
from click.testing import CliRunner

from robust_adp.app.cli import main

from .conftest import CONFIGS, ROOT

ARM = CONFIGS / "arm_rise.toml"

SWEEP = f"""
name = "outputs"
base = "{ARM.as_posix()}"
set = ["sim.t1=0.2"]
chunk_size = 1
[output]
trajectories = true
decimate = 10
[[axis]]
path = "controller.ks"
values = [150.0, 210.0]
"""

TUNE = f"""
name = "outputs"
base = "{ARM.as_posix()}"
set = ["sim.t1=0.2", "sim.solver='dopri5'"]
sign_width = 0.05
gradient = "forward"
iterations = 6
[objective]
rmse = 1.0
[[param]]
path = "controller.ks"
log = true
lower = 1.0
"""


def invoke(args):
    # As in test_cli: no persistent compilation cache, so the tests leave ~/.cache alone.
    return CliRunner().invoke(main, [str(a) for a in args], env={"ROBUST_ADP_CACHE": ""})


def without_phases(text: str) -> list[str]:
    """The lines of a command's stderr less its phase lines (`[  12.3 s] tracing ...`)."""
    return [line for line in text.splitlines() if not re.match(r"\[ *\d+\.\d s\] ", line)]


def one_line(result, start: str) -> str:
    """The single line a refused command printed (on stderr, nothing on stdout)."""
    assert "Traceback" not in result.output, result.output
    assert result.stdout == "", result.output
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.output
    assert lines[0].startswith(start), lines[0]
    return lines[0]


def snapshot(root: pathlib.Path) -> dict:
    """Every path under `root` (hidden ones too) with the bytes of each file."""
    return {
        str(p.relative_to(root)): p.read_bytes() if p.is_file() else None
        for p in sorted(root.rglob("*"))
    }


def fake_run_block(plan, block, devices=None):
    """`run_block` without simulating: the engine's outputs for the variants of block `block`
    of `plan` (the types and shapes it gives, from `placeholder_results`), every variant ok,
    `rmse` = 1 + its row of the grid."""
    from robust_adp.sweep._sweep import placeholder_results

    rows = plan.grid.rows(block)
    results = placeholder_results(plan, len(rows))
    results["rmse"] = rows + 1.0
    return results, np.full(len(rows), "")


def fake_sweep_dir(
    directory: pathlib.Path, manifest: str | None = None, spec: str = SWEEP
) -> pathlib.Path:
    """A finished sweep directory as `robust-adp sweep` leaves it (its store, the markers of
    its blocks and sweep.json), for the spec `spec` (written beside it, `<name>.toml`) and the
    values of `fake_run_block`; `manifest`: the text to put in its sweep.json instead."""
    from robust_adp.app.sweep import _chunks, _tasks

    path = directory.with_name(directory.name + ".toml")
    path.write_text(spec)
    with pytest.MonkeyPatch.context() as patch:  # whatever a test has put in their place
        patch.setattr(_tasks, "run_block", fake_run_block)
        patch.setattr(_chunks, "run_task", _tasks.run_task)
        _chunks.run_sweep(path, directory, echo=lambda message: None)
    if manifest is not None:
        (directory / "sweep.json").write_text(manifest)
    return directory


def fake_results(path: pathlib.Path) -> pathlib.Path:
    """`path`: the netCDF export of a finished `fake_sweep_dir`, made beside it (`<name>.sweep`)."""
    from robust_adp.app.sweep import export

    return export(fake_sweep_dir(path.with_suffix(".sweep")), path)


@pytest.fixture
def no_work(monkeypatch):
    """Make simulating, sweeping (a block task, or a block's simulation) and tracing a tuning
    rollout fail the test."""
    import robust_adp.app._reproduce
    import robust_adp.app._run
    from robust_adp.app.sweep import _chunks, _tasks
    from robust_adp.tune._tune import Rollout

    def work(*args, **kwargs):
        raise AssertionError("work started before the refusal")

    monkeypatch.setattr(robust_adp.app._run, "run_config", work)
    monkeypatch.setattr(robust_adp.app._reproduce, "run_config", work)
    monkeypatch.setattr(_chunks, "run_task", work)
    monkeypatch.setattr(_tasks, "run_block", work)
    monkeypatch.setattr(Rollout, "map", work)


@pytest.fixture
def inputs(tmp_path):
    """The arguments of every command that writes an --out, inputs made under `tmp_path`."""
    from robust_adp.app.sweep import export

    inputs = tmp_path / "inputs"
    inputs.mkdir()
    (inputs / "sweep.toml").write_text(SWEEP)
    (inputs / "tune.toml").write_text(TUNE)
    sweep_dir = fake_sweep_dir(inputs / "swept")
    export(sweep_dir, inputs / "results.nc")
    return {
        "run": ["run", ARM, "--set", "sim.t1=0.2", "--no-figures"],
        "reproduce": ["reproduce", "--configs", CONFIGS, "--quiet"],
        "sweep": ["sweep", inputs / "sweep.toml"],
        "tune": ["tune", inputs / "tune.toml"],
        "merge": ["merge", sweep_dir],
        "plot": ["plot", inputs / "results.nc"],
    }


COMMANDS = ("run", "reproduce", "sweep", "tune", "merge", "plot")


@pytest.fixture
def read_only(tmp_path):
    """A directory this process cannot write in: mode 555, or immutable where that does not
    stop the user (root)."""
    directory = tmp_path / "read-only"
    directory.mkdir()
    directory.chmod(0o555)
    immutable = False
    if os.access(directory, os.W_OK):
        immutable = subprocess.run(["chattr", "+i", str(directory)], capture_output=True)
        immutable = immutable.returncode == 0
        if not immutable or os.access(directory, os.W_OK):
            directory.chmod(0o755)
            pytest.skip("no way to make a directory this user cannot write")
    yield directory
    if immutable:
        subprocess.run(["chattr", "-i", str(directory)], check=True)
    directory.chmod(0o755)


# --- An --out that cannot be written: refused first ------------------------------------------


@pytest.mark.parametrize("command", COMMANDS)
def test_out_under_a_file_is_refused_before_any_work(command, inputs, tmp_path, no_work):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    out = blocker / "out"
    before = snapshot(tmp_path)
    result = invoke([*inputs[command], "--out", out])
    assert result.exit_code == 2, result.output
    assert one_line(result, "error: ") == f"error: --out {out}: {blocker} is not a directory"
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("command", COMMANDS)
def test_out_in_a_read_only_directory_is_refused_before_any_work(
    command, inputs, read_only, tmp_path, no_work
):
    out = read_only / "runs" / "out"
    before = snapshot(tmp_path)
    result = invoke([*inputs[command], "--out", out])
    assert result.exit_code == 2, result.output
    line = one_line(result, "error: ")
    assert line.startswith(f"error: --out {out}: {read_only} is not writable (")
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("command", COMMANDS)
def test_an_out_another_process_writes_is_refused_with_its_pid(command, inputs, tmp_path, no_work):
    out = tmp_path / "out"
    # The lock another robust-adp process holds: an flock on .out.lock beside it, its pid in it.
    fd = os.open(tmp_path / ".out.lock", os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        os.write(fd, b"4242\n")
        result = invoke([*inputs[command], "--out", out])
    finally:
        os.close(fd)
    assert result.exit_code == 2, result.output
    line = one_line(result, "error: ")
    assert line == f"error: --out {out}: another robust-adp process is writing it (pid 4242)"
    assert not out.exists()


def test_run_does_not_replace_a_directory_holding_other_files(tmp_path, no_work):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("not a run's")
    before = snapshot(tmp_path)
    result = invoke(["run", ARM, "--out", out])
    assert result.exit_code == 2, result.output
    line = one_line(result, "error: ")
    assert line.startswith(f"error: --out {out}: holds notes.txt, which is not part of a run")
    assert snapshot(tmp_path) == before


# --- Whole run directories, one writer at a time ---------------------------------------------


def _process(*args, env=None):
    command = [sys.executable, "-m", "robust_adp.app.cli", *map(str, args)]
    return subprocess.Popen(
        command,
        cwd=ROOT,
        env={**os.environ, "ROBUST_ADP_CACHE": "", **(env or {})},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def test_two_runs_into_one_out_at_once_one_writes_it_whole(tmp_path):
    out = tmp_path / "out"
    processes = {
        t1: _process("run", ARM, "--set", f"sim.t1={t1}", "--no-figures", "--out", out)
        for t1 in (0.2, 0.3)
    }
    outputs = {t1: p.communicate(timeout=600) for t1, p in processes.items()}
    codes = {t1: p.returncode for t1, p in processes.items()}
    assert sorted(codes.values()) == [0, 2], (codes, outputs)
    t1 = next(t for t, code in codes.items() if code == 0)
    loser = next(t for t in codes if t != t1)
    refusal = outputs[loser][1].splitlines()
    pid = processes[t1].pid
    assert refusal == [f"error: --out {out}: another robust-adp process is writing it (pid {pid})"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no lock, no temporaries
    assert sorted(p.name for p in out.iterdir()) == ["config.toml", "metrics.json", "trajectory.nc"]
    config = tomllib.loads((out / "config.toml").read_text())
    metrics = json.loads((out / "metrics.json").read_text())
    with xr.open_dataset(out / "trajectory.nc", engine="h5netcdf") as dataset:
        last = float(dataset["time"][-1])
        saved = json.loads(dataset.attrs["metrics"])
    assert config["sim"]["t1"] == metrics["t_final"] == t1
    assert last == pytest.approx(t1, abs=1e-12)
    assert saved == metrics


def _previous_run(out: pathlib.Path) -> dict:
    """A complete earlier run directory (its files need not be real: nothing reads them)."""
    out.mkdir()
    (out / "config.toml").write_text("[sim]\nt1 = 0.1\n")
    (out / "metrics.json").write_text('{"t_final": 0.1}\n')
    (out / "trajectory.nc").write_bytes(b"earlier trajectory")
    (out / "tracking.png").write_bytes(b"earlier figure")
    return snapshot(out.parent)


def test_ctrl_c_of_a_real_run_exits_130_and_keeps_the_earlier_run(tmp_path):
    out = tmp_path / "out"
    before = _previous_run(out)
    process = _process("run", ARM, "--set", "sim.t1=0.2", "--out", out)
    lock = tmp_path / ".out.lock"
    deadline = time.time() + 120
    while time.time() < deadline and process.poll() is None:
        if lock.exists() and lock.read_text().strip() == str(process.pid):
            break
        time.sleep(0.01)
    stderr = ""
    for _ in range(20):  # as at the keyboard: again if a first one was lost
        process.send_signal(signal.SIGINT)
        try:
            _, stderr = process.communicate(timeout=3)
            break
        except subprocess.TimeoutExpired:
            continue
    assert process.returncode == 130, stderr
    assert stderr == f"interrupted: {out} unchanged\n"
    assert snapshot(tmp_path) == before


LOST_INTERRUPT = """
import sys, time, weakref
import robust_adp.app._run
from robust_adp.app.cli import main

class Thing:
    pass

def run_config(study, **options):
    def callback(ref):
        raise KeyboardInterrupt  # a Ctrl-C landing in a weakref callback: Python drops it
    thing = Thing()
    ref = weakref.ref(thing, callback)
    del thing
    time.sleep(60)

robust_adp.app._run.run_config = run_config
sys.argv = ["robust-adp", *sys.argv[1:]]
main()
"""


def test_a_ctrl_c_python_drops_in_a_callback_still_ends_the_command(tmp_path):
    out = tmp_path / "out"
    before = _previous_run(out)
    command = [sys.executable, "-c", LOST_INTERRUPT, "run", ARM, "--set", "sim.t1=0.2"]
    proc = subprocess.run(
        [*map(str, command), "--quiet", "--out", str(out)],
        cwd=ROOT,
        env={**os.environ, "ROBUST_ADP_CACHE": ""},
        capture_output=True,
        text=True,
        timeout=50,  # the stand-in simulation sleeps for 60 s
    )
    assert proc.returncode == 130, proc.stderr
    assert proc.stderr == f"interrupted: {out} unchanged\n"
    assert snapshot(tmp_path) == before


def _fake_run(monkeypatch, trajectory):
    """`run` with a stand-in simulation; `trajectory(run)` makes the dataset to write."""
    import robust_adp.app._run

    def run_config(study, **options):
        metrics = {"status": "ok", "rmse": 1.0, "energy": 2.0, "wall_time_s": 0.0}
        return SimpleNamespace(config=study, metrics=metrics)

    monkeypatch.setattr(robust_adp.app._run, "run_config", run_config)
    monkeypatch.setattr(robust_adp.app._run, "trajectory_dataset", trajectory)


def test_ctrl_c_while_a_run_is_written_keeps_the_earlier_run(tmp_path, monkeypatch):
    out = tmp_path / "out"
    before = _previous_run(out)

    def interrupted(run):  # after config.toml and metrics.json, before trajectory.nc
        raise KeyboardInterrupt

    _fake_run(monkeypatch, interrupted)
    result = invoke(["run", ARM, "--set", "sim.t1=0.2", "--quiet", "--out", out])
    assert result.exit_code == 130, result.output
    assert result.stderr == f"interrupted: {out} unchanged\n"
    assert snapshot(tmp_path) == before


def test_a_finished_run_replaces_the_earlier_one_whole(tmp_path, monkeypatch):
    out = tmp_path / "out"
    _previous_run(out)
    _fake_run(monkeypatch, lambda run: xr.Dataset({"x": ("time", np.zeros(3))}))
    result = invoke(["run", ARM, "--set", "sim.t1=0.2", "--no-figures", "--out", out])
    assert result.exit_code == 0, result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    assert sorted(p.name for p in out.iterdir()) == ["config.toml", "metrics.json", "trajectory.nc"]
    assert tomllib.loads((out / "config.toml").read_text())["sim"]["t1"] == 0.2


def test_ctrl_c_of_reproduce_keeps_the_earlier_directory(tmp_path, monkeypatch):
    import robust_adp.app._reproduce

    out = tmp_path / "reproduce"
    out.mkdir()
    (out / "table.txt").write_text("earlier table\n")
    before = snapshot(tmp_path)

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(robust_adp.app._reproduce, "run_config", interrupted)
    result = invoke(["reproduce", "--configs", CONFIGS, "--quiet", "--out", out])
    assert result.exit_code == 130, result.output
    assert result.stderr == f"interrupted: {out} unchanged\n"
    assert snapshot(tmp_path) == before


# --- Sweeps: validated before writing, resumable after Ctrl-C, damaged manifests -------------


def test_a_sweep_with_an_invalid_set_writes_nothing_and_the_corrected_rerun_runs(
    tmp_path, monkeypatch
):
    from robust_adp.app.sweep import _store, _tasks

    spec = tmp_path / "sweep.toml"
    spec.write_text(SWEEP)
    out = tmp_path / "out"
    before = snapshot(tmp_path)
    # 0.2 s in steps of 0.04 s is 5 output steps, which decimate = 10 does not divide.
    result = invoke(["sweep", spec, "--set", "sim.output_dt=0.04", "--out", out])
    assert result.exit_code == 2, result.output
    line = one_line(result, "error: base 'base': ")
    assert "decimate" in line and "5 output steps" in line
    assert snapshot(tmp_path) == before
    monkeypatch.setattr(_tasks, "run_block", fake_run_block)
    result = invoke(["sweep", spec, "--set", "sim.output_dt=0.02", "--out", out])
    assert result.exit_code == 0, result.output
    assert sorted(_store.done(out)) == [0, 1]  # both blocks written and marked done
    results = _store.open_results(out)
    np.testing.assert_array_equal(results["rmse"].values, [1.0, 2.0])
    assert list(results["status"].values) == ["ok", "ok"]
    # The states kept every 10 steps of 0.02 s: the corrected setting is the one that ran.
    np.testing.assert_allclose(results["time"].values, [0.0, 0.2], atol=1e-12)


def test_a_sweep_whose_every_variant_is_invalid_writes_nothing(tmp_path):
    spec = tmp_path / "sweep.toml"
    spec.write_text(SWEEP.replace("[150.0, 210.0]", "[-1.0, -2.0]"))
    before = snapshot(tmp_path)
    result = invoke(["sweep", spec, "--out", tmp_path / "out"])
    assert result.exit_code == 2, result.output
    line = one_line(result, "error: base 'base': every variant is invalid, e.g. controller.ks")
    assert "\n" not in line
    assert snapshot(tmp_path) == before


def test_ctrl_c_of_a_sweep_keeps_its_finished_chunks_and_the_rerun_resumes(tmp_path, monkeypatch):
    from robust_adp.app.sweep import _store, _tasks

    spec = tmp_path / "sweep.toml"
    spec.write_text(SWEEP)
    out = tmp_path / "out"
    calls = []

    def interrupted_second(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return fake_run_block(*args, **kwargs)

    monkeypatch.setattr(_tasks, "run_block", interrupted_second)
    result = invoke(["sweep", spec, "--out", out])
    assert result.exit_code == 130, result.output
    assert result.stderr == f"interrupted: 1 of 2 chunks kept in {out}; rerun to resume\n"
    # The first block is in the store and marked done; the second is neither.
    assert sorted(p.name for p in (out / "done").iterdir()) == ["block_000000.json"]
    with xr.open_zarr(out / "results.zarr", consolidated=False) as stored:
        assert list(stored["status"].values) == ["ok", ""]
    assert not (tmp_path / ".out.lock").exists()
    calls.clear()
    monkeypatch.setattr(_tasks, "run_block", interrupted_second)
    result = invoke(["sweep", spec, "--out", out])
    assert result.exit_code == 0, result.output
    assert "(1 of this shard's 2 already done)" in result.output
    assert len(calls) == 1  # only the second block ran again
    assert sorted(_store.done(out)) == [0, 1]
    results = _store.open_results(out)
    np.testing.assert_array_equal(results["rmse"].values, [1.0, 2.0])
    assert list(results["status"].values) == ["ok", "ok"]


DAMAGED_MANIFESTS = ['{"fingerprint": "ab', "{}", "[]", '{"fingerprint": 3}', "\x00\xff"]


@pytest.mark.parametrize("manifest", DAMAGED_MANIFESTS)
def test_merge_of_a_damaged_sweep_json_is_one_line(manifest, tmp_path):
    source = fake_sweep_dir(tmp_path / "swept", manifest)
    result = invoke(["merge", source, "--out", tmp_path / "merged"])
    assert result.exit_code == 2, result.output
    assert f"{source / 'sweep.json'}" in one_line(result, "error: ")
    assert not (tmp_path / "merged").exists()


@pytest.mark.parametrize("manifest", DAMAGED_MANIFESTS[:2])
def test_resuming_a_sweep_with_a_damaged_sweep_json_is_one_line(manifest, tmp_path, no_work):
    spec = tmp_path / "sweep.toml"
    spec.write_text(SWEEP)
    out = fake_sweep_dir(tmp_path / "out", manifest)
    before = snapshot(tmp_path)
    result = invoke(["sweep", spec, "--out", out])
    assert result.exit_code == 2, result.output
    assert f"{out / 'sweep.json'}" in one_line(result, "error: ")
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("content", ["text", "netcdf"])
def test_plot_of_a_file_that_is_not_a_sweeps_results_is_one_line(content, tmp_path):
    path = tmp_path / "results.nc"
    if content == "text":
        path.write_text("name = 'not netCDF'\n")
    else:  # a run's trajectory, say: netCDF without variants or status
        xr.Dataset({"x": ("time", np.zeros(3))}).to_netcdf(path, engine="h5netcdf")
    before = snapshot(tmp_path)
    result = invoke(["plot", path])
    assert result.exit_code == 2, result.output
    assert one_line(result, f"error: {path}: not a")
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("source", ["results.nc", "results.sweep"])
def test_plot_replaces_its_figures_instead_of_rewriting_them(source, tmp_path):
    fake_results(tmp_path / "results.nc")  # exported from the sweep directory results.sweep
    # The grid axis controller.ks is the dimension `ks`.
    figure = tmp_path / "figures" / "curve_rmse_ks.png"
    figure.parent.mkdir()
    figure.write_bytes(b"earlier figure")
    os.link(figure, tmp_path / "earlier.png")  # the earlier file, whatever happens to the name
    result = invoke(["plot", tmp_path / source, "--out", tmp_path / "figures"])
    assert result.exit_code == 0, result.output
    # One curve per metric of the arm's sweep against its one grid axis, and nothing else.
    metrics = ("rmse", "energy", "critic_weight_error", "actor_weight_error")
    assert sorted(p.name for p in figure.parent.iterdir()) == sorted(
        f"curve_{metric}_ks.png" for metric in metrics
    )
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "earlier.png").read_bytes() == b"earlier figure"


def test_export_replaces_its_own_earlier_export_whole(tmp_path):
    swept = fake_sweep_dir(tmp_path / "swept")
    path = tmp_path / "results.nc"
    assert invoke(["export", swept, path]).exit_code == 0
    os.link(path, tmp_path / "earlier.nc")  # the earlier file, whatever happens to the name
    earlier = path.read_bytes()
    result = invoke(["export", swept, path])
    assert result.exit_code == 0, result.output
    assert result.output == f"wrote {path}\n"
    assert (tmp_path / "earlier.nc").read_bytes() == earlier  # renamed over, not rewritten
    with xr.open_dataset(path, engine="h5netcdf") as dataset:
        np.testing.assert_array_equal(dataset["rmse"].values, [1.0, 2.0])


@pytest.mark.parametrize(
    "content", ["notes", "netcdf", "directory"], ids=["text", "other-netcdf", "directory"]
)
def test_export_refuses_to_overwrite_what_is_not_an_export(content, tmp_path):
    swept = fake_sweep_dir(tmp_path / "swept")
    path = tmp_path / "results.nc"
    if content == "notes":
        path.write_text("my notes\n")
    elif content == "netcdf":  # a run's trajectory, say
        xr.Dataset({"x": ("time", np.zeros(3))}).to_netcdf(path, engine="h5netcdf")
    else:
        path.mkdir()
    before = snapshot(tmp_path)
    result = invoke(["export", swept, path])
    assert result.exit_code == 2, result.output
    if content == "directory":  # click's own check of NETCDF
        assert "is a directory" in result.output and "--out" not in result.output
    else:
        line = one_line(result, f"error: {path}: ")
        assert line.endswith("is not a sweep's netCDF export; use another path or remove it")
    assert snapshot(tmp_path) == before


# --- Tuning: every spec error first, best.toml replaced whole, Ctrl-C exits 130 --------------


@pytest.mark.parametrize(
    "edit, words",
    [
        (("lower = 1.0", "lower = 1.0\nupper = 10.0"), "initial value 210 is outside [1, 10]"),
        (("lower = 1.0", "lower = 1.0\ninitial = 0.5"), "initial value 0.5 is outside"),
        (("lower = 1.0", "upper = 0.0"), "needs a positive upper bound"),
        (('path = "controller.ks"', 'path = "controller.kind"'), "RISE has no field 'kind'"),
        (("[objective]", '[optimizer]\nname = "lbfgs"\n[objective]'), "cannot step"),
    ],
)
def test_tune_spec_errors_come_before_compiling_or_writing(edit, words, tmp_path, no_work):
    spec = tmp_path / "tune.toml"
    spec.write_text(TUNE.replace(*edit))
    before = snapshot(tmp_path)
    result = invoke(["tune", spec, "--out", tmp_path / "out"])
    assert result.exit_code == 2, result.output
    assert words in one_line(result, "error: ")
    assert snapshot(tmp_path) == before


@pytest.fixture(scope="module")
def interrupted_tune(tmp_path_factory):
    """A tune interrupted at the first iteration whose loss beats iteration 0's, after its
    best.toml was written; a hard link keeps the file iteration 0 wrote."""
    from robust_adp.app.tune import _run as tune_run

    directory = tmp_path_factory.mktemp("tune")
    spec = directory / "tune.toml"
    spec.write_text(TUNE)
    out = directory / "out"
    real_tune = tune_run.tune

    def tune(*args, callback, **kwargs):
        def each(iteration):
            callback(iteration)
            if iteration.iteration == 0:
                os.link(out / "best.toml", directory / "best0.toml")
            elif not (out / "best.toml").read_text().startswith("# best so far: iteration 0,"):
                raise KeyboardInterrupt

        return real_tune(*args, callback=each, **kwargs)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(tune_run, "tune", tune)
        result = invoke(["tune", spec, "--out", out])
    return SimpleNamespace(result=result, out=out, best0=directory / "best0.toml")


def test_tune_replaces_best_toml_instead_of_rewriting_it(interrupted_tune):
    out = interrupted_tune.out
    # The file iteration 0 wrote is unchanged: each improvement renamed a new file over it.
    assert interrupted_tune.best0.read_text().startswith("# best so far: iteration 0,")
    best = (out / "best.toml").read_text()
    assert best.startswith("# best so far: iteration ") and ", loss " in best
    assert not best.startswith("# best so far: iteration 0,")
    assert tomllib.loads(best)["controller"]["ks"]


def test_ctrl_c_of_a_tune_exits_130_keeping_history_and_best(interrupted_tune):
    result, out = interrupted_tune.result, interrupted_tune.out
    assert result.exit_code == 130, result.output
    last = without_phases(result.stderr)
    assert len(last) == 1 and "Traceback" not in result.output
    iteration = int((out / "best.toml").read_text().split()[5].rstrip(","))
    assert last[0].startswith(
        f"interrupted: {out} keeps history.csv (iterations 0 to {iteration}) and best.toml ("
    )
    history = (out / "history.csv").read_text()
    assert history.endswith("\n")
    rows = history.splitlines()[1:]
    assert [int(row.split(",")[0]) for row in rows] == list(range(iteration + 1))
    names = sorted(p.name for p in out.iterdir())
    assert names == ["best.toml", "history.csv", "initial.toml"]  # no tuned.toml, no temporaries
    assert not (out.parent / ".out.lock").exists()


# --- The atomic writers ----------------------------------------------------------------------


def test_an_interrupted_atomic_write_leaves_the_earlier_file(tmp_path, monkeypatch):
    from robust_adp.app import _atomic

    path = tmp_path / "best.toml"
    path.write_text("earlier\n")

    def interrupted(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(_atomic.os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        _atomic.write_text(path, "later\n")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["best.toml"]
    assert path.read_text() == "earlier\n"


def test_a_killed_writers_temporaries_are_removed_and_a_set_aside_run_put_back(tmp_path):
    from robust_adp.app import _atomic

    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"], text=True, capture_output=True
    ).stdout.strip()
    (tmp_path / f".out.{dead}-0123abcd.tmp").mkdir()
    (tmp_path / f".out.{dead}-4567cdef.old").mkdir()
    (tmp_path / f".out.{dead}-4567cdef.old" / "config.toml").write_text("earlier\n")
    (tmp_path / f".mine.{os.getpid()}-89abcdef.tmp").mkdir()  # a live writer's: kept
    with _atomic.OutputLock(tmp_path / "out"):
        assert sorted(p.name for p in tmp_path.iterdir()) == [
            f".mine.{os.getpid()}-89abcdef.tmp",
            ".out.lock",
            "out",
        ]
    assert (tmp_path / "out" / "config.toml").read_text() == "earlier\n"
    shutil.rmtree(tmp_path / f".mine.{os.getpid()}-89abcdef.tmp")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_the_lock_is_released_and_its_parents_removed_when_nothing_was_written(tmp_path):
    from robust_adp.app import _atomic

    out = tmp_path / "runs" / "sweeps" / "x"
    with _atomic.OutputLock(out):
        with pytest.raises(_atomic.OutputLocked, match=f"pid {os.getpid()}"):
            _atomic.OutputLock(out).acquire()
    assert list(tmp_path.iterdir()) == []
