"""The zarr store of a sweep from a spec: its layout (one block per chunk), dimensions,
CF metadata, the spec read back from its attributes, shards sharing one directory, name
clashes refused, export to netCDF."""

import json
import os
import re
import subprocess
import sys
import textwrap
import tomllib
from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from click.testing import CliRunner

import robust_adp as radp
from robust_adp.app import sweep_dataset
from robust_adp.app.cli import main
from robust_adp.app.config import load_config
from robust_adp.app.sweep import SpecError, SweepSpec, _store, export, read_spec, run_sweep
from robust_adp.app.sweep._chunks import layout
from robust_adp.app.sweep._spec import fingerprint
from robust_adp.app.sweep._tasks import prepare

from .conftest import CONFIGS

ARM = CONFIGS / "arm_rise.toml"
TV = CONFIGS / "arm_tv_rise.toml"

# Two labelled bases, a zip of two axes, Monte Carlo draws of an initial condition and a plant
# parameter, kept states: every kind of dimension and variable a spec sweep writes.
EVERYTHING = f"""
name = "everything"
description = "labelled bases, a zip, Monte Carlo, kept states"
set = ["sim.t1=0.05", "sim.output_dt=0.01"]
chunk_size = 4

[base]
rise = "{ARM}"
tv_rise = "{TV}"

[[axis]]
path = "learner.kc"
values = [400.0, 800.0]
zip = "learning"

[[axis]]
path = "learner.ka2"
values = [2.0, 3.0]
zip = "learning"

[monte_carlo]
samples = 2
seed = 11

[[monte_carlo.param]]
path = "initial.q.0"
uniform = [0.0, 1.0]

[[monte_carlo.param]]
path = "plant.zeta.1"
name = "zeta1"
percent = 10.0

[output]
trajectories = true
decimate = 1
"""


def write(directory, text, name="spec.toml"):
    path = directory / name
    path.write_text(textwrap.dedent(text))
    return path


@pytest.fixture(scope="module")
def everything(tmp_path_factory):
    directory = tmp_path_factory.mktemp("everything")
    spec = write(directory, EVERYTHING)
    out = directory / "out"
    return spec, out, run_sweep(spec, out, echo=lambda m: None)


def test_the_dimensions_are_the_bases_the_zip_group_and_the_samples(everything):
    _, _, data = everything
    assert data["rmse"].dims == ("base", "learning", "sample")
    assert list(data["base"].values) == ["rise", "tv_rise"]
    np.testing.assert_array_equal(data["kc"].values, [400.0, 800.0])
    assert data["kc"].dims == data["ka2"].dims == ("learning",)
    # The same seeded draws for both bases (their plants are the same): 1-D on `sample`.
    rng = np.random.default_rng(11)
    q0, u = rng.uniform(0.0, 1.0, size=2), rng.uniform(-1, 1, size=2)
    np.testing.assert_array_equal(data["q_0"].values, q0)
    np.testing.assert_allclose(data["zeta1"].values, 1.0 * (1 + u * 0.1), rtol=1e-15)
    assert data["zeta1"].dims == ("sample",)
    assert data["trajectory.plant.q"].dims[:4] == ("base", "learning", "sample", "time")
    np.testing.assert_allclose(data["time"].values, np.linspace(0.0, 0.05, 6), atol=1e-15)
    assert (data["status"].values == "ok").all()
    point = data.sel(base="tv_rise").isel(learning=1)
    assert (float(point["kc"]), float(point["ka2"])) == (800.0, 3.0)


def test_kept_states_share_the_dimensions_of_trajectory_nc(everything):
    """Kept states lie on the dimensions trajectory.nc uses (`joint`, `weight`, ...), so they
    align by label with each other and with the final weights: the last kept critic weights
    are the final ones, and joint angles minus joint rates stay (..., time, joint)."""
    _, _, data = everything
    assert data["trajectory.plant.q"].dims[-2:] == ("time", "joint")
    assert data["trajectory.plant.dq"].dims[-1] == "joint"
    assert data["trajectory.learner.critic_weights"].dims[-1] == "weight"
    assert data["trajectory.learner.covariance"].dims[-2:] == ("weight", "weight_column")
    # The basis terms of (3.38), psi = [x1^2, x1 x2, x2^2, x3^2, x3^2 cos q2, x3 x4,
    # x3 x4 cos q2, x4^2], in the labels of x = [e1, s] on the joints q1, q2.
    e1, e2, s1, s2 = "e_q1", "e_q2", "s_q1", "s_q2"
    assert list(data["weight"].values) == [
        f"{e1}^2", f"{e1} {e2}", f"{e2}^2", f"{s1}^2", f"{s1}^2 cos q2", f"{s1} {s2}",
        f"{s1} {s2} cos q2", f"{s2}^2",
    ]  # fmt: skip
    assert list(data["joint"].values) == ["q1", "q2"]
    difference = data["trajectory.plant.q"] - data["trajectory.plant.dq"]
    assert difference.dims == data["trajectory.plant.q"].dims
    last = data["trajectory.learner.critic_weights"].isel(time=-1)
    xr.testing.assert_allclose(
        last.drop_vars("time"), data["final_critic_weights"], rtol=1e-12, atol=0
    )


def test_every_variable_and_coordinate_has_units_and_long_name(everything):
    _, _, data = everything
    for name, variable in data.variables.items():
        assert variable.attrs.get("long_name"), name
        assert isinstance(variable.attrs.get("units"), str) and variable.attrs["units"], name
    expected = {
        "rmse": "rad",  # the tracking error e1 is in rad
        "energy": "N m",  # a sum of joint torques
        "q_0": "rad",  # an initial joint angle
        "time": "s",
        "trajectory.plant.q": "rad",
        "trajectory.plant.dq": "rad/s",
        "zeta1": "1",  # a plant parameter: no units declared
    }
    assert {k: data[k].attrs["units"] for k in expected} == expected
    assert data.attrs["Conventions"] == "CF-1.10"
    assert data.attrs["monte_carlo_seed"] == 11
    assert data.attrs["provenance_seed_monte_carlo_seed"] == "11"
    assert data["ideal_weights"].dims == ("weight",)
    study = load_config(ARM)
    np.testing.assert_array_equal(data["ideal_weights"], study.metrics.ideal_weights)


def test_the_spec_round_trips_from_the_attributes(everything):
    """The spec's text in the attributes reads back as the same spec, and with it the same
    resolved bases (the fingerprint covers both); each base's resolved config is there too."""
    spec, _, data = everything
    original, studies = read_spec(spec)
    again = write(spec.parent, data.attrs["sweep_spec"], "again.toml")
    assert SweepSpec.model_validate(tomllib.loads(data.attrs["sweep_spec"])) == original
    assert fingerprint(*read_spec(again)) == data.attrs["fingerprint"]
    bases = json.loads(data.attrs["base_configs"])
    assert bases == {label: study.raw for label, study in studies.items()}
    assert json.loads(data.attrs["sweep_overrides"]) == []


def test_each_block_is_one_zarr_chunk_and_the_markers_tile_the_grid(everything):
    _, out, data = everything
    markers = _store.done(out)
    assert len(markers) == data.attrs["num_blocks"] == 2  # a base each (2 x 2 per block)
    covered = np.zeros(data["status"].shape, int)
    for record in markers.values():
        covered[tuple(slice(*record["region"][d]) for d in data["status"].dims)] += 1
        assert record["variants"] == 4 and record["status"] == {"ok": 4}
    assert (covered == 1).all()
    with xr.open_zarr(out / "results.zarr", consolidated=False) as stored:
        for name, variable in stored.data_vars.items():
            if "sample" in variable.dims:
                chunks = dict(zip(variable.dims, variable.encoding["chunks"], strict=True))
                assert (chunks["base"], chunks["learning"], chunks["sample"]) == (1, 2, 2), name
    # No pickled objects: every array is numbers or UTF-8 strings.
    for path in (out / "results.zarr").glob("*/zarr.json"):
        kind = json.loads(path.read_text())["data_type"]
        assert kind in ("float64", "int64", "int32", "string"), (path, kind)


def test_draws_relative_to_the_base_differ_by_base(tmp_path):
    """`percent` draws scale each base's own value: two bases with different plants get
    (base, sample) draws, each its base's value times the same seeded factors."""
    for label, zeta0 in (("light", 4.0), ("heavy", 6.0)):
        write(
            tmp_path,
            f'extends = "{ARM}"\n[plant]\nzeta = [{zeta0}, 1.0, 1.0, 1.2, 9.81]\n',
            f"{label}.toml",
        )
    spec = write(
        tmp_path,
        """
        name = "two_plants"
        [base]
        light = "light.toml"
        heavy = "heavy.toml"
        [monte_carlo]
        samples = 3
        seed = 4
        [[monte_carlo.param]]
        path = "plant.zeta.0"
        percent = 5.0
        """,
    )
    dataset = layout(prepare(spec), spec.read_text(), [])
    factor = 1 + np.random.default_rng(4).uniform(-1, 1, size=3) * 0.05
    assert dataset["zeta_0"].dims == ("base", "sample")
    np.testing.assert_allclose(dataset["zeta_0"].values, [4.0 * factor, 6.0 * factor], rtol=1e-15)


@pytest.mark.parametrize(
    "axes, words",
    [
        (
            '[[axis]]\npath = "plant.zeta.0"\nvalues = [5.0]\n'
            '[[axis]]\npath = "model.zeta.0"\nvalues = [5.0]',
            "axis zeta_0: names two axes (plant.zeta.0 and model.zeta.0); set `name`",
        ),
        (
            '[[axis]]\npath = "controller.beta"\nname = "rmse"\nvalues = [5.0]',
            "axis rmse: axis controller.beta is named like a variable of the results",
        ),
        (
            '[[axis]]\npath = "controller.beta"\nvalues = [5.0]\nzip = "kc"\n'
            '[[axis]]\npath = "learner.kc"\nvalues = [5.0]\nzip = "kc"',
            "axis kc: names two axes",
        ),
    ],
    ids=["same-leaf-name", "named-like-a-variable", "zip-named-like-a-member"],
)
def test_names_that_clash_are_refused_before_anything_is_written(tmp_path, axes, words):
    model = '"model.kind=\'two_link_arm\'", "model.zeta=[5.0, 1.0, 1.0, 1.2, 9.81]"'
    text = f'name = "clash"\nbase = "{ARM}"\nset = [{model}]\n{axes}\n'
    spec = write(tmp_path, text)
    with pytest.raises(SpecError) as info:
        prepare(spec)
    assert str(info.value).startswith(words), str(info.value)
    result = CliRunner().invoke(main, ["sweep", str(spec), "--out", str(tmp_path / "out")])
    assert result.exit_code == 2 and result.output.startswith("error: axis "), result.output
    assert len(result.output.splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_python_sweep_refuses_a_clash_before_tracing(monkeypatch):
    import diffrax as dfx

    def refuse(*args, **kwargs):
        raise AssertionError("traced")

    monkeypatch.setattr(dfx, "diffeqsolve", refuse)
    study = load_config(ARM)
    axes = [radp.Grid("controller.beta", [1.0]), radp.Grid("learner.kc", [1.0], name="beta")]
    with pytest.raises(ValueError, match="beta: names two axes"):
        sweep_dataset(study.loop, axes, sim=study.sim)


SHARED = f"""
name = "shared"
base = "{ARM}"
set = ["sim.t1=0.05"]
chunk_size = 1

[[axis]]
path = "controller.beta"
values = [2.0, 3.0, 4.0]
"""


@pytest.mark.slow
@pytest.mark.ci
def test_shards_fill_one_shared_directory_and_the_export_equals_the_store(tmp_path):
    """Two shards write their blocks into the same directory (the second from the command
    line, `--out` a netCDF file: the directory is `shared.sweep` beside it); once the second
    has finished the results are complete, equal a sweep in one piece, and the netCDF file
    holds them. Before that, an export is refused with one line."""
    spec = write(tmp_path, SHARED)
    shared = tmp_path / "shared.sweep"
    assert run_sweep(spec, shared, shard=(1, 2), echo=lambda m: None) is None
    with pytest.raises(SpecError, match="1 of 3 chunks done"):
        export(shared, tmp_path / "early.nc")
    assert not (tmp_path / "early.nc").exists()
    netcdf = tmp_path / "shared.nc"
    result = CliRunner().invoke(main, ["sweep", str(spec), "--out", str(netcdf), "--shard", "0/2"])
    assert result.exit_code == 0, result.output
    assert "3 variants: ok 3" in result.output
    whole = run_sweep(spec, tmp_path / "whole", echo=lambda m: None)
    stored = _store.open_results(shared)
    xr.testing.assert_identical(stored.drop_attrs(), whole.drop_attrs())
    xr.testing.assert_identical(xr.load_dataset(netcdf, engine="h5netcdf"), stored)


def test_a_finished_stores_metadata_is_consolidated(tmp_path):
    """`xr.open_zarr(OUT/results.zarr)`, as the docs write it, opens the finished store from
    its consolidated metadata: no warning about unconsolidated metadata."""
    import warnings

    from .test_outputs import fake_sweep_dir

    store = fake_sweep_dir(tmp_path / "swept") / "results.zarr"
    assert "consolidated_metadata" in json.loads((store / "zarr.json").read_text())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with xr.open_zarr(store) as opened:
            assert opened["status"].values.tolist() == ["ok", "ok"]
            assert opened["rmse"].attrs["units"] == "rad"


# --- A partially written store read directly; a changed spec; data synced before its marker ---
#
# These assume only what the store promises: a block is done once its marker
# `OUT/done/block_NNNNNN.json` exists, the marker is put in place by a rename (or link) of a
# synced temporary file (named `.NAME.PID-TOKEN.tmp` as every atomic file), and every file
# the block's data went to is synced (`os.fsync` or `os.fdatasync`) before that. They do not
# name the functions that write the store; the fingerprint test runs the block task itself.


def _grid_spec(directory):
    # test_sweep's spec: a process that ran it has the engine compiled for it already.
    from .test_sweep import GRID

    return write(directory, GRID)


def _markers(out):
    return sorted(p.name for p in (out / "done").glob("block_*.json"))


def _contents(root):
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def half_done(tmp_path_factory):
    """The 3 x 2 grid of `test_sweep.GRID` (two blocks of 4 and 2 variants) after the first of
    two shards: block 0 written and marked, block 1 laid out only."""
    directory = tmp_path_factory.mktemp("half")
    spec = _grid_spec(directory)
    assert run_sweep(spec, directory / "out", shard=(0, 2), echo=lambda m: None) is None
    assert _markers(directory / "out") == ["block_000000.json"]
    return spec, directory / "out"


def _copy(half_done, tmp_path):
    import shutil

    spec, out = half_done
    shutil.copytree(out, tmp_path / "out")
    return spec, tmp_path / "out"


def test_a_partially_written_store_reads_nan_empty_and_zero_where_unwritten(half_done):
    """Opened directly with xarray (as docs/sweeps.md shows), the variants of the block not yet
    run read as the documented fill values: NaN for every float, "" for the strings, 0 for
    the counts; the written block holds its values."""
    _, out = half_done
    with xr.open_zarr(out / "results.zarr", consolidated=False) as stored:
        data = stored.load()
    written, unwritten = data.sel(ks=[150.0, 210.0]), data.sel(ks=[260.0])
    floats = [n for n, v in data.data_vars.items() if v.dtype.kind == "f" and "ks" in v.dims]
    assert {"rmse", "energy", "final_critic_weights"} <= set(floats)
    for name in floats:
        assert np.all(np.isnan(unwritten[name].values)), name
        if name != "ideal_weights":
            assert np.all(np.isfinite(written[name].values)), name
    assert list(unwritten["status"].values.ravel()) == ["", ""]
    assert list(written["status"].values.ravel()) == ["ok"] * 4
    assert list(unwritten["invalid_reason"].values.ravel()) == ["", ""]
    np.testing.assert_array_equal(unwritten["num_steps"].values, 0)
    assert np.all(written["num_steps"].values > 0)


def test_a_block_task_refuses_a_spec_changed_since_the_layout(half_done, tmp_path):
    """A task of a store laid out from one spec, handed a spec that differs (as a Dask worker
    that reads the spec after it was edited): refused with one line, the store untouched."""
    from robust_adp.app.sweep._tasks import BlockTask, run_task

    spec, out = _copy(half_done, tmp_path)
    edited = tmp_path / "edited.toml"  # a path this process has not read a spec from
    edited.write_text(spec.read_text().replace('"sim.t1=0.3"', '"sim.t1=0.2"'))
    assert edited.read_text() != spec.read_text()
    before = _contents(out)
    task = BlockTask(str(edited), (), str(out), "base", 1, 1)
    with pytest.raises(SpecError, match="the spec or a base config changed since"):
        run_task(task)
    assert _contents(out) == before


class _Recorder:
    """Records `os.fsync` and `os.fdatasync` (by the path of the descriptor) and the renames
    and links that put a file in place, and when each new block marker first exists, with
    the store's files then; `crash_at_marker` raises where a marker would be synced or put
    in place."""

    class Crash(BaseException):
        """A crash between a block's data and its marker (not an `Exception`: nothing
        catches it on the way out)."""

    def __init__(self, monkeypatch, out, crash_at_marker=False):
        self.out, self.crash, self.crashed_at = out, crash_at_marker, None
        self.events, self.markers = [], {}
        self.existing = {p.name for p in (out / "done").glob("block_*.json")}
        for name in ("fsync", "fdatasync", "replace", "rename", "link"):
            original = getattr(os, name)
            monkeypatch.setattr(os, name, self._wrap(name, original))

    def _in_markers(self, path) -> bool:
        return Path(path).resolve().parent == (self.out / "done").resolve()

    def _wrap(self, name, original):
        def call(*args, **kwargs):
            synced = name in ("fsync", "fdatasync")
            paths = [os.readlink(f"/proc/self/fd/{args[0]}")] if synced else list(args[:2])
            if self.crash and any(self._in_markers(p) for p in paths):
                self.crashed_at = [p for p in paths if self._in_markers(p)][0]
                raise self.Crash(f"crash at {name} {paths}")
            result = original(*args, **kwargs)
            self.events.append((name, [str(Path(p).resolve()) for p in paths]))
            for path in sorted((self.out / "done").glob("block_*.json")):
                if path.name not in self.markers and path.name not in self.existing:
                    self.markers[path.name] = (len(self.events), _contents(self.out / STORE))
            return result

        return call


STORE = "results.zarr"


def test_a_blocks_data_files_are_synced_before_its_marker_exists(half_done, tmp_path, monkeypatch):
    spec, out = _copy(half_done, tmp_path)
    before = _contents(out / STORE)
    recorder = _Recorder(monkeypatch, out)
    run_sweep(spec, out, echo=lambda m: None)
    assert sorted(recorder.markers) == ["block_000001.json"]
    index, at_marker = recorder.markers["block_000001.json"]
    written = sorted(p for p in at_marker if at_marker[p] != before.get(p))
    assert len(written) >= 5, written  # every variable of the block went to its own chunk
    synced = {p for name, paths in recorder.events[:index] if "sync" in name for p in paths}
    unsynced = [p for p in written if str((out / STORE / p).resolve()) not in synced]
    assert not unsynced, f"written but not synced before the marker: {unsynced}"


def test_a_crash_before_the_marker_leaves_a_block_that_the_resume_rewrites(
    half_done, tmp_path, monkeypatch
):
    """Killed once the block's data is written but before its marker: no marker, and the
    resumed sweep runs the block again, so data torn by the crash does not survive, and
    removes the torn temporary marker the killed process left (`.NAME.PID-TOKEN.tmp`, with
    the pid of a process that is gone)."""
    spec, out = _copy(half_done, tmp_path / "crash")
    _, whole = _copy(half_done, tmp_path / "whole")
    expected = run_sweep(spec, whole, echo=lambda m: None)
    before = _contents(out / STORE)
    with monkeypatch.context() as patch:
        recorder = _Recorder(patch, out, crash_at_marker=True)
        with pytest.raises(_Recorder.Crash):
            run_sweep(spec, out, echo=lambda m: None)
    assert _markers(out) == ["block_000000.json"] and not recorder.markers
    written = [p for p, data in _contents(out / STORE).items() if before.get(p) != data]
    assert written, "the crash came before the block's data"
    for path in written:  # torn: a crash of the machine loses what was not synced
        (out / STORE / path).write_bytes(b"")
    # This process's own exit path removed its temporary; a killed one leaves it behind.
    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True).stdout.strip()  # fmt: skip
    torn = re.sub(r"\.\d+-", f".{gone}-", Path(recorder.crashed_at).name, count=1)
    assert torn.startswith(".block_000001.json.") and gone in torn
    (out / "done" / torn).write_text('{"number": 1, "reg')
    lines = []
    resumed = run_sweep(spec, out, echo=lines.append)
    assert "(1 of this shard's 2 already done)" in lines[0]
    xr.testing.assert_identical(resumed.drop_attrs(), expected.drop_attrs())
    assert not [p for p in (out / "done").iterdir() if p.name.startswith(".")]


def test_a_shard_runs_the_chunks_numbered_i_modulo_n_across_every_base(tmp_path):
    """Two labelled bases of three chunks each: chunks 0-2 are base `a`'s blocks, 3-5 base
    `b`'s. Shard 0/2 runs chunks 0, 2, 4 (a's blocks 0 and 2, b's block 1) and shard 1/2 the
    others, so each chunk runs once and the shards split the work evenly."""
    from robust_adp.app.sweep import _chunks, _tasks

    from .test_outputs import ARM, SWEEP, fake_run_block

    spec = tmp_path / "bases.toml"
    spec.write_text(
        SWEEP.replace(f'base = "{ARM.as_posix()}"\n', "")
        .replace("values = [150.0, 210.0]", "values = [150.0, 180.0, 210.0]")
        .replace("[output]", f'[base]\na = "{ARM.as_posix()}"\nb = "{ARM.as_posix()}"\n[output]')
    )
    ran = {0: [], 1: []}
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(_tasks, "run_block", fake_run_block)
        for index in (0, 1):

            def recorded(task, devices=None, _index=index):
                ran[_index].append((task.base, task.block))
                return _tasks.run_task(task, devices)

            patch.setattr(_chunks, "run_task", recorded)
            run_sweep(spec, tmp_path / "swept", shard=(index, 2), echo=lambda message: None)
    assert ran[0] == [("a", 0), ("a", 2), ("b", 1)]
    assert ran[1] == [("a", 1), ("b", 0), ("b", 2)]
