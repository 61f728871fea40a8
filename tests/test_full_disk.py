"""A full disk: every command that writes says so in one line (exit status 2, naming the file and
what it kept), leaves nothing that looks complete (no temporaries, no lock, no finished-looking
output), and runs once there is space again.

Each test runs on two disks. `tmpfs`: a small tmpfs mounted under the test's directory, where
this process may mount one (root), filled to leave a few pages free, so that the kernel refuses
the writes (ENOSPC) inside every library. `injected`, everywhere: the write calls of this
process's writers (`os.write`, `Path.write_bytes`, `Path.write_text`) and of zarr's store raise
ENOSPC for a file under the directory once the bytes there would exceed its capacity. A real
interpreter runs `run` too (HDF5 crashed it at exit, exit status 139): on the tmpfs, or with its
file size limited (RLIMIT_FSIZE, the kernel's EFBIG), which needs no privileges.

The simulations are stand-ins (`fake_run_block`, a fake `run_config`) except in the tuning test,
which tunes twice for a few iterations (marked slow; CI runs it).
"""

import errno
import json
import os
import pathlib
import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest
import xarray as xr

from .conftest import ROOT
from .test_outputs import ARM, SWEEP, TUNE, fake_run_block, fake_sweep_dir, invoke, one_line

FULL = os.strerror(errno.ENOSPC)
PAGE = 4096


def _size_under(root: pathlib.Path, skip: str) -> int:
    total = 0
    for directory, _, files in os.walk(root):
        for name in files:
            path = pathlib.Path(directory) / name
            if path.name != skip:
                total += path.stat().st_size
    return total


class Tmpfs:
    """A 4 MiB tmpfs at `path`; `fill(leave)` leaves about `leave` bytes free, `clear()` frees
    them again. `LOCK`: the room a lock file takes (a page)."""

    FILLER = ".filler"
    LOCK = PAGE

    def __init__(self, path: pathlib.Path):
        self.path = path
        path.mkdir()
        mounted = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", "size=4m", "tmpfs", str(path)], capture_output=True
        )
        if mounted.returncode != 0:
            path.rmdir()
            pytest.skip("no tmpfs can be mounted here (not root, or no mount rights)")

    def fill(self, leave: int = 0) -> None:
        free = os.statvfs(self.path)
        room = free.f_bavail * free.f_frsize - leave
        with open(self.path / self.FILLER, "ab") as filler:
            filler.write(b"\0" * max(room, 0))

    def clear(self) -> None:
        (self.path / self.FILLER).unlink(missing_ok=True)

    def close(self) -> None:
        subprocess.run(["umount", "-l", str(self.path)], check=True)


class Injected:
    """A directory whose files may hold `capacity` bytes in all, the write calls of this
    process raising ENOSPC beyond (no capacity: unlimited). `LOCK`: the room a lock file takes
    (its pid)."""

    FILLER = ".filler"
    LOCK = 16

    def __init__(self, path: pathlib.Path, monkeypatch):
        import zarr.storage._local as zarr_local

        self.path, self.capacity = path, None
        path.mkdir()
        root = str(path.resolve()) + os.sep

        def refuse(target, size: int) -> None:
            target = os.path.abspath(target)
            if self.capacity is None or not target.startswith(root):
                return
            if _size_under(self.path, self.FILLER) + size > self.capacity:
                raise OSError(errno.ENOSPC, FULL)

        real_write = os.write

        def write(fd, data):
            try:
                target = os.readlink(f"/proc/self/fd/{fd}")
            except OSError:
                target = ""
            refuse(target, len(data))
            return real_write(fd, data)

        real_bytes, real_text = pathlib.Path.write_bytes, pathlib.Path.write_text

        def write_bytes(self_, data):
            refuse(self_, memoryview(data).nbytes)
            return real_bytes(self_, data)

        def write_text(self_, data, *args, **kwargs):
            refuse(self_, len(data.encode()))
            return real_text(self_, data, *args, **kwargs)

        real_put = zarr_local._put

        def put(target, value, exclusive=False):
            refuse(target, len(value.as_buffer_like()))
            return real_put(target, value, exclusive=exclusive)

        monkeypatch.setattr(os, "write", write)
        monkeypatch.setattr(pathlib.Path, "write_bytes", write_bytes)
        monkeypatch.setattr(pathlib.Path, "write_text", write_text)
        monkeypatch.setattr(zarr_local, "_put", put)

    def fill(self, leave: int = 0) -> None:
        self.capacity = _size_under(self.path, self.FILLER) + leave

    def clear(self) -> None:
        self.capacity = None

    def close(self) -> None:
        pass


@pytest.fixture(params=["tmpfs", "injected"])
def disk(request, tmp_path, monkeypatch):
    made = Tmpfs(tmp_path / "disk") if request.param == "tmpfs" else None
    made = made or Injected(tmp_path / "disk", monkeypatch)
    yield made
    made.close()


def left_on(disk) -> list[str]:
    """What a command left on the disk (but the filler), hidden files included."""
    return sorted(
        str(p.relative_to(disk.path)) for p in disk.path.rglob("*") if p.name != disk.FILLER
    )


# --- run ------------------------------------------------------------------------------------

# A trajectory of about 1.6 MB: beyond the free pages left, after config.toml and metrics.json.
BIG = 200_000


def _fake_run(monkeypatch):
    import robust_adp.app._run

    def run_config(study, **options):
        metrics = {"status": "ok", "rmse": 1.0, "energy": 2.0, "wall_time_s": 0.0}
        return SimpleNamespace(config=study, metrics=metrics)

    def trajectory(run):
        return xr.Dataset({"x": ("time", np.arange(BIG, dtype=float))})

    monkeypatch.setattr(robust_adp.app._run, "run_config", run_config)
    monkeypatch.setattr(robust_adp.app._run, "trajectory_dataset", trajectory)


def test_run_on_a_full_disk_is_one_line_and_leaves_nothing(disk, monkeypatch):
    _fake_run(monkeypatch)
    out = disk.path / "out"
    disk.fill(leave=3 * PAGE)  # room for the lock, config.toml and metrics.json
    result = invoke(["run", ARM, "--no-figures", "--quiet", "--out", out])
    assert result.exit_code == 2, result.output
    line = one_line(result, "error: ")
    assert line == f"error: --out {out}: cannot write {out}/trajectory.nc ({FULL}); {out} unchanged"
    assert left_on(disk) == []  # no run directory, no temporary, no lock
    disk.clear()
    result = invoke(["run", ARM, "--no-figures", "--quiet", "--out", out])
    assert result.exit_code == 0, result.output
    assert left_on(disk) == ["out", "out/config.toml", "out/metrics.json", "out/trajectory.nc"]
    with xr.open_dataset(out / "trajectory.nc", engine="h5netcdf") as dataset:
        np.testing.assert_array_equal(dataset["x"].values, np.arange(BIG))


FAKE_RUN = f"""
import resource, sys
from types import SimpleNamespace
import numpy as np
import xarray as xr
import robust_adp.app._run
from robust_adp.app.cli import main

def run_config(study, **options):
    metrics = {{"status": "ok", "rmse": 1.0, "energy": 2.0, "wall_time_s": 0.0}}
    return SimpleNamespace(config=study, metrics=metrics)

robust_adp.app._run.run_config = run_config
robust_adp.app._run.trajectory_dataset = lambda run: xr.Dataset(
    {{"x": ("time", np.arange({BIG}, dtype=float))}}
)
limit = int(sys.argv.pop(1))
if limit:
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
sys.argv = ["robust-adp", *sys.argv[1:]]
main()
"""


@pytest.mark.parametrize("where", ["tmpfs", "file-size-limit"])
def test_a_real_run_on_a_full_disk_exits_2_instead_of_crashing(where, tmp_path):
    if where == "tmpfs":
        place = Tmpfs(tmp_path / "disk")
        place.fill(leave=4 * PAGE)
        limit, reason = 0, FULL
    else:
        place = SimpleNamespace(path=tmp_path / "disk", FILLER="", close=lambda: None)
        place.path.mkdir()
        # The process may write files of 64 KiB: the trajectory (1.6 MB) is refused.
        limit, reason = 2**16, os.strerror(errno.EFBIG)
    out = place.path / "out"
    try:
        process = subprocess.run(
            [sys.executable, "-c", FAKE_RUN, str(limit), "run", str(ARM), "--no-figures"]
            + ["--quiet", "--out", str(out)],
            cwd=ROOT,
            env={**os.environ, "ROBUST_ADP_CACHE": ""},
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert process.returncode == 2, (process.returncode, process.stderr[-3000:])
        assert process.stdout == ""
        assert process.stderr.splitlines() == [
            f"error: --out {out}: cannot write {out}/trajectory.nc ({reason}); {out} unchanged"
        ]
        assert left_on(place) == []
    finally:
        place.close()


# --- sweep, merge, export -------------------------------------------------------------------


def _spec(directory: pathlib.Path) -> pathlib.Path:
    spec = directory / "sweep.toml"
    spec.write_text(SWEEP)
    return spec


def _attributes(out: pathlib.Path) -> dict:
    return json.loads((out / "results.zarr" / "zarr.json").read_text())["attributes"]


def _assert_finished(out: pathlib.Path) -> None:
    from robust_adp.app.sweep import _store

    results = _store.open_results(out)
    np.testing.assert_array_equal(results["rmse"].values, [1.0, 2.0])
    assert list(results["status"].values) == ["ok", "ok"]
    assert "summary" in _attributes(out)


@pytest.mark.parametrize("when", ["at-layout", "at-the-second-chunk"])
def test_sweep_on_a_full_disk_is_one_line_keeps_its_chunks_and_resumes(
    when, disk, tmp_path, monkeypatch
):
    from robust_adp.app.sweep import _tasks

    spec, out = _spec(tmp_path), disk.path / "out"

    filled = []

    def filling(plan, block, devices=None):
        if block == 1 and when == "at-the-second-chunk" and not filled:
            disk.fill(leave=0)
            filled.append(block)
        return fake_run_block(plan, block, devices)

    monkeypatch.setattr(_tasks, "run_block", filling)
    if when == "at-layout":
        disk.fill(leave=disk.LOCK)  # room for the lock, not for the store
    result = invoke(["sweep", spec, "--out", out])
    assert result.exit_code == 2, result.output
    line = result.stderr.splitlines()[-1]
    assert len(result.stderr.splitlines()) == 1 and "Traceback" not in result.output, line
    store = out / "results.zarr"
    if when == "at-layout":
        assert line == f"error: --out {out}: cannot write {store} ({FULL}); {out} unchanged"
        assert left_on(disk) == []
    else:
        assert line == (
            f"error: --out {out}: cannot write {store} ({FULL}); "
            f"1 of 2 chunks kept in {out}; rerun to resume"
        )
        assert sorted(p.name for p in (out / "done").iterdir()) == ["block_000000.json"]
        assert "summary" not in _attributes(out)
        assert not [p for p in left_on(disk) if p.rsplit("/", 1)[-1].startswith(".")]
        disk.clear()
        refused = invoke(["export", out, tmp_path / "e.nc"])
        assert refused.exit_code == 2 and "1 of 2 chunks done" in refused.stderr, refused.output
    disk.clear()
    result = invoke(["sweep", spec, "--out", out])
    assert result.exit_code == 0, result.output
    _assert_finished(out)


def _shards(directory: pathlib.Path) -> list[pathlib.Path]:
    """The two shard directories of the test sweep, each with one of its two chunks."""
    from robust_adp.app.sweep import _chunks, _tasks

    spec = _spec(directory)
    shards = []
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(_tasks, "run_block", fake_run_block)
        for index in (0, 1):
            shard = directory / f"shard{index}"
            _chunks.run_sweep(spec, shard, shard=(index, 2), echo=lambda message: None)
            shards.append(shard)
    return shards


def test_merge_on_a_full_disk_is_one_line_and_the_rerun_completes(disk, tmp_path):
    first, second = _shards(tmp_path)
    out = disk.path / "merged"
    result = invoke(["merge", first, "--out", out])
    assert result.exit_code == 1, result.output  # one of two chunks: not finished yet
    disk.fill(leave=disk.LOCK)
    result = invoke(["merge", second, "--out", out])
    assert result.exit_code == 2, result.output
    line = one_line(result, "error: ")
    assert line == (
        f"error: --out {out}: cannot write {out / 'results.zarr'} ({FULL}); "
        f"1 of 2 chunks kept in {out}; rerun the merge"
    )
    assert "summary" not in _attributes(out)
    assert not [p for p in left_on(disk) if p.rsplit("/", 1)[-1].startswith(".")]
    disk.clear()
    result = invoke(["merge", second, "--out", out])
    assert result.exit_code == 0, result.output
    _assert_finished(out)


@pytest.mark.parametrize("earlier", [False, True])
def test_export_on_a_full_disk_is_one_line_and_keeps_the_earlier_file(earlier, disk, tmp_path):
    swept = fake_sweep_dir(tmp_path / "swept")
    path = disk.path / "results.nc"
    if earlier:
        assert invoke(["export", swept, path]).exit_code == 0
    before = path.read_bytes() if earlier else None
    disk.fill(leave=disk.LOCK)
    result = invoke(["export", swept, path])
    assert result.exit_code == 2, result.output
    line = one_line(result, "error: ")
    assert line == f"error: {path}: cannot write {path} ({FULL}); {path} unchanged"
    assert left_on(disk) == (["results.nc"] if earlier else [])
    assert (path.read_bytes() if earlier else None) == before
    disk.clear()
    result = invoke(["export", swept, path])
    assert result.exit_code == 0, result.output
    with xr.open_dataset(path, engine="h5netcdf") as dataset:
        np.testing.assert_array_equal(dataset["rmse"].values, [1.0, 2.0])


def test_plot_on_a_full_tmpfs_is_one_line_and_keeps_the_earlier_figures(tmp_path):
    """Only on the tmpfs: matplotlib writes its files itself, past the injected write calls."""
    from .test_outputs import fake_results

    results = fake_results(tmp_path / "results.nc")
    disk = Tmpfs(tmp_path / "disk")
    try:
        figures = disk.path / "figures"
        assert invoke(["plot", results, "--out", figures]).exit_code == 0
        before = {p.name: p.read_bytes() for p in figures.iterdir()}
        disk.fill(leave=disk.LOCK)
        result = invoke(["plot", results, "--out", figures, "--figure-format", "svg"])
        assert result.exit_code == 2, result.output
        line = one_line(result, f"error: --out {figures}: cannot write {figures}/")
        assert line.endswith(f"({FULL}); {figures} unchanged"), line
        assert {p.name: p.read_bytes() for p in figures.iterdir()} == before
        assert left_on(disk) == ["figures", *sorted(f"figures/{name}" for name in before)]
    finally:
        disk.close()


# --- tune -----------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.ci
def test_tune_on_a_full_disk_is_one_line_and_what_it_keeps_agrees(disk, tmp_path, monkeypatch):
    from robust_adp.app.tune import _run as tune_run

    spec = tmp_path / "tune.toml"
    spec.write_text(TUNE.replace("iterations = 6", "iterations = 3"))
    out = disk.path / "out"
    real_tune = tune_run.tune

    def tune(*args, callback, **kwargs):
        def each(iteration):
            if iteration.iteration == 2:
                disk.fill(leave=0)
            callback(iteration)

        return real_tune(*args, callback=each, **kwargs)

    monkeypatch.setattr(tune_run, "tune", tune)
    # --quiet: no phase lines, so the error is all of stderr.
    result = invoke(["tune", spec, "--out", out, "--quiet"])
    assert result.exit_code == 2, result.output
    line = result.stderr.splitlines()[-1]
    assert len(result.stderr.splitlines()) == 1 and "Traceback" not in result.output, line
    assert line.startswith(f"error: --out {out}: cannot write {out}/"), line
    said = line.split("; ", 1)[1]
    assert said.startswith(f"{out} keeps history.csv (iterations 0 to ") and said.endswith(
        "no tuned.toml written"
    ), said
    last = int(said.split("iterations 0 to ")[1].split(")")[0])
    history = (out / "history.csv").read_text()
    assert history.endswith("\n")
    assert [int(row.split(",")[0]) for row in history.splitlines()[1:]] == list(range(last + 1))
    assert sorted(p.name for p in out.iterdir()) == ["best.toml", "history.csv", "initial.toml"]
    assert not (disk.path / ".out.lock").exists()
    disk.clear()
    monkeypatch.setattr(tune_run, "tune", real_tune)
    result = invoke(["tune", spec, "--out", out])
    assert result.exit_code == 0, result.output
    assert (out / "tuned.toml").is_file() and (out / "result.json").is_file()


# --- the writers ----------------------------------------------------------------------------


def test_a_line_the_disk_cuts_short_is_removed_again(tmp_path, monkeypatch):
    from robust_adp.app import _atomic

    log = _atomic.LineLog(tmp_path / "history.csv", "iteration,loss\n")
    log.append("0,1.5\n")
    real_write = os.write

    def half_then_full(fd, data):
        if len(data) > 2:
            return real_write(fd, bytes(data[: len(data) // 2]))
        raise OSError(errno.ENOSPC, FULL)

    monkeypatch.setattr(os, "write", half_then_full)
    with pytest.raises(_atomic.WriteFailed, match=f"cannot write .*history.csv \\({FULL}\\)"):
        log.append("1,1.25\n")
    monkeypatch.setattr(os, "write", real_write)
    log.close()
    assert (tmp_path / "history.csv").read_text() == "iteration,loss\n0,1.5\n"


def test_a_file_the_disk_cannot_sync_is_not_published(tmp_path, monkeypatch):
    from robust_adp.app import _atomic

    path = tmp_path / "best.toml"
    path.write_text("earlier\n")

    def failing(fd):
        raise OSError(errno.EIO, os.strerror(errno.EIO))

    monkeypatch.setattr(_atomic.os, "fsync", failing)
    with pytest.raises(_atomic.WriteFailed, match="cannot write .*best.toml"):
        _atomic.write_text(path, "later\n")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["best.toml"]
    assert path.read_text() == "earlier\n"


def test_a_lock_the_disk_cannot_take_is_not_left_behind(tmp_path, monkeypatch):
    from robust_adp.app import _atomic

    def full(fd, data):
        raise OSError(errno.ENOSPC, FULL)

    monkeypatch.setattr(_atomic.os, "write", full)
    with pytest.raises(_atomic.WriteFailed):
        _atomic.OutputLock(tmp_path / "runs" / "out").acquire()
    assert list(tmp_path.iterdir()) == []


def test_a_write_failure_survives_pickling_as_a_dask_workers_error():
    import pickle

    from robust_adp.app import _atomic

    failure = _atomic.WriteFailed(errno.ENOSPC, FULL, "/x/results.zarr").keeping("1 of 2 kept")
    again = pickle.loads(pickle.dumps(failure))
    assert (type(again), str(again), again.kept) == (type(failure), str(failure), "1 of 2 kept")
