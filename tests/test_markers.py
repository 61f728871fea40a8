"""A sweep is finished only when every block 0..N-1 of the grid its store describes has its
marker: forged, stray, duplicated and out-of-range markers, a `num_blocks` that is not the
grid's, and a variable whose metadata names an unknown codec never make a partial store pass
for a whole one. `export`, `plot` and `merge` refuse such a store in one line; a resumed sweep
reruns the blocks its markers do not mark (and refuses attributes that are not its grid's).

Every case starts from one partial store made by the sweep's own code (the test sweep of
tests/test_outputs.py, two blocks of one variant, interrupted after its first block, the
simulation a stand-in) copied and damaged as the case says.
"""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from .test_outputs import SWEEP, fake_run_block, invoke, snapshot


@pytest.fixture(scope="module")
def partial(tmp_path_factory) -> Path:
    """A sweep directory whose first of two blocks is done and marked, its spec beside it."""
    from robust_adp.app._atomic import Interrupted
    from robust_adp.app.sweep import _chunks, _tasks

    directory = tmp_path_factory.mktemp("partial")
    spec = directory / "sweep.toml"
    spec.write_text(SWEEP)

    def first_only(plan, block, devices=None):
        if block == 1:
            raise KeyboardInterrupt
        return fake_run_block(plan, block, devices)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(_tasks, "run_block", first_only)
        patch.setattr(_chunks, "run_task", _tasks.run_task)
        with pytest.raises(Interrupted):
            _chunks.run_sweep(spec, directory / "swept", echo=lambda message: None)
    return directory


def _marker(out: Path, number: int) -> Path:
    return out / "done" / f"block_{number:06d}.json"


def _first_marker(out: Path) -> dict:
    return json.loads(_marker(out, 0).read_text())


def _write_marker(out: Path, number: int, record: dict) -> None:
    _marker(out, number).write_text(json.dumps(record) + "\n")


def _set_attribute(out: Path, key: str, value) -> None:
    path = out / "results.zarr" / "zarr.json"
    metadata = json.loads(path.read_text())
    metadata["attributes"][key] = value
    path.write_text(json.dumps(metadata))


def _unknown_codec(out: Path) -> None:
    path = out / "results.zarr" / "rmse" / "zarr.json"
    metadata = json.loads(path.read_text())
    metadata["codecs"] = [{"name": "no_such_codec", "configuration": {}}]
    path.write_text(json.dumps(metadata))


def _damage(out: Path, kind: str) -> None:
    first = _first_marker(out)
    if kind == "stray-markers":  # two markers of other numbers than the missing block's
        for number in (5, 7):
            _write_marker(out, number, first | {"number": number})
    elif kind == "duplicated-marker":  # block 1's file holds block 0's marker
        _write_marker(out, 1, first)
    elif kind == "forged-marker":  # block 1's number, block 0's region and count
        _write_marker(out, 1, first | {"number": 1})
    elif kind == "marker-of-another-number":  # block 1's region and count, block 0's number
        _write_marker(out, 1, first | {"region": {"ks": [1, 2]}})
    elif kind == "region-outside-the-grid":
        _write_marker(out, 1, first | {"number": 1, "region": {"ks": [5, 6]}})
    elif kind == "wrong-variant-count":
        _write_marker(out, 1, first | {"number": 1, "region": {"ks": [1, 2]}, "variants": 3})
    elif kind == "marker-not-an-object":
        _marker(out, 1).write_text("[1, 2]\n")
    elif kind.startswith("num-blocks-"):
        value = {"zero": 0, "negative": -2, "huge": 10**12, "non-numeric": "two", "one": 1}
        _set_attribute(out, "num_blocks", value[kind.removeprefix("num-blocks-")])
    elif kind == "unknown-codec":
        _unknown_codec(out)
    elif kind == "blocks-and-num-blocks-forged":  # one block of both variants, consistently
        path = out / "results.zarr" / "status" / "zarr.json"
        metadata = json.loads(path.read_text())
        metadata["chunk_grid"]["configuration"]["chunk_shape"] = [2]
        path.write_text(json.dumps(metadata))
        _set_attribute(out, "num_blocks", 1)
    else:
        raise KeyError(kind)


MARKER_DAMAGES = [
    "stray-markers",
    "duplicated-marker",
    "forged-marker",
    "marker-of-another-number",
    "region-outside-the-grid",
    "wrong-variant-count",
    "marker-not-an-object",
]
STORE_DAMAGES = [
    "num-blocks-zero",
    "num-blocks-negative",
    "num-blocks-huge",
    "num-blocks-non-numeric",
    "num-blocks-one",
    "unknown-codec",
    "blocks-and-num-blocks-forged",
]


@pytest.fixture
def damaged(request, partial, tmp_path) -> Path:
    out = tmp_path / "swept"
    shutil.copytree(partial / "swept", out)
    shutil.copy(partial / "sweep.toml", tmp_path / "sweep.toml")
    _damage(out, request.param)
    return out


def _one_line(result) -> str:
    assert "Traceback" not in result.output, result.output
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    return lines[0]


@pytest.mark.parametrize("damaged", MARKER_DAMAGES + STORE_DAMAGES, indirect=True)
def test_export_refuses_a_store_that_is_not_whole(damaged, tmp_path):
    before = snapshot(tmp_path)
    result = invoke(["export", damaged, tmp_path / "export.nc"])
    assert result.exit_code == 2, result.output
    line = _one_line(result)
    assert str(damaged) in line
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("damaged", MARKER_DAMAGES + STORE_DAMAGES, indirect=True)
def test_plot_refuses_a_store_that_is_not_whole(damaged, tmp_path):
    before = snapshot(tmp_path)
    result = invoke(["plot", damaged, "--out", tmp_path / "figures"])
    assert result.exit_code == 2, result.output
    assert str(damaged / "results.zarr") in _one_line(result)
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("damaged", MARKER_DAMAGES + STORE_DAMAGES, indirect=True)
def test_merge_refuses_a_source_whose_markers_or_attributes_are_not_its_grids(damaged, tmp_path):
    before = snapshot(tmp_path)
    result = invoke(["merge", damaged, "--out", tmp_path / "merged"])
    assert result.exit_code == 2, result.output
    assert str(damaged) in _one_line(result)
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("damaged", MARKER_DAMAGES, indirect=True)
def test_a_resumed_sweep_reruns_the_blocks_no_marker_marks(damaged, tmp_path, monkeypatch):
    from robust_adp.app.sweep import _store, _tasks

    ran = []

    def recording(plan, block, devices=None):
        ran.append(block)
        return fake_run_block(plan, block, devices)

    monkeypatch.setattr(_tasks, "run_block", recording)
    result = invoke(["sweep", tmp_path / "sweep.toml", "--out", damaged])
    assert result.exit_code == 0, result.output
    assert ran == [1]
    results = _store.open_results(damaged)
    np.testing.assert_array_equal(results["rmse"].values, [1.0, 2.0])
    assert list(results["status"].values) == ["ok", "ok"]
    assert sorted(_store.done(damaged)) == [0, 1]


@pytest.mark.parametrize("damaged", STORE_DAMAGES, indirect=True)
def test_a_resumed_sweep_refuses_attributes_that_are_not_its_grids(damaged, tmp_path, monkeypatch):
    from robust_adp.app.sweep import _tasks

    def work(*args, **kwargs):
        raise AssertionError("a block ran in a store whose layout was not checked")

    monkeypatch.setattr(_tasks, "run_block", work)
    before = snapshot(tmp_path)
    result = invoke(["sweep", tmp_path / "sweep.toml", "--out", damaged])
    assert result.exit_code == 2, result.output
    assert str(damaged / "results.zarr") in _one_line(result)
    assert snapshot(tmp_path) == before


def test_a_merge_copies_the_region_of_the_blocks_number_not_its_markers(tmp_path):
    """Two shards, the second's marker naming the first block's region: refused, nothing
    copied; the grid gives each block's region."""
    from robust_adp.app.sweep import _chunks, _store, _tasks

    spec = tmp_path / "sweep.toml"
    spec.write_text(SWEEP)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(_tasks, "run_block", fake_run_block)
        for index in (0, 1):
            _chunks.run_sweep(spec, tmp_path / f"s{index}", shard=(index, 2), echo=print)
    second = tmp_path / "s1"
    record = json.loads(_marker(second, 1).read_text())
    assert record["region"] == {"ks": [1, 2]}
    result = invoke(["merge", tmp_path / "s0", second, "--out", tmp_path / "merged"])
    assert result.exit_code == 0, result.output
    merged = _store.open_results(tmp_path / "merged")
    np.testing.assert_array_equal(merged["rmse"].values, [1.0, 2.0])
    _write_marker(second, 1, record | {"region": {"ks": [0, 1]}})
    result = invoke(["merge", tmp_path / "s0", second, "--out", tmp_path / "again"])
    assert result.exit_code == 2 and "block_000001.json" in _one_line(result)
    assert not (tmp_path / "again").exists()


@pytest.mark.parametrize("command", ["export", "plot", "merge"])
def test_an_unknown_codec_in_a_finished_store_is_one_line(command, tmp_path):
    from .test_outputs import fake_sweep_dir

    swept = fake_sweep_dir(tmp_path / "swept")
    _unknown_codec(swept)
    args = {
        "export": ["export", swept, tmp_path / "export.nc"],
        "plot": ["plot", swept, "--out", tmp_path / "figures"],
        "merge": ["merge", swept, "--out", tmp_path / "merged"],
    }[command]
    before = snapshot(tmp_path)
    result = invoke(args)
    assert result.exit_code == 2, result.output
    line = _one_line(result)
    assert str(swept / "results.zarr") in line and "no_such_codec" in line, line
    assert snapshot(tmp_path) == before


def test_a_forged_shape_is_refused_before_anything_is_loaded(partial, tmp_path):
    """A status of 10^9 variants in blocks of one, and num_blocks to match: refused from the
    metadata, before any array of that size is allocated."""
    from robust_adp.app.sweep import SpecError, _store

    out = tmp_path / "swept"
    shutil.copytree(partial / "swept", out)
    path = out / "results.zarr" / "status" / "zarr.json"
    metadata = json.loads(path.read_text())
    metadata["shape"] = [10**9]
    path.write_text(json.dumps(metadata))
    _set_attribute(out, "num_blocks", 10**9)
    with pytest.raises(SpecError, match="not a sweep's store \\(a shape of 1e\\+09 variants\\)"):
        _store.block_grid(out)
    result = invoke(["merge", out, "--out", tmp_path / "merged"])
    assert result.exit_code == 2 and "a shape of 1e+09 variants" in _one_line(result)


@pytest.mark.parametrize(
    "damaged, why",
    [
        ("stray-markers", "block 5 is not among the 2 blocks of the grid"),
        ("forged-marker", "its region is {'ks': [0, 1]}, not {'ks': [1, 2]}"),
        ("marker-of-another-number", "its number is 0, not 1"),
        ("wrong-variant-count", "its variant count is 3, not 1"),
        ("marker-not-an-object", "not a JSON object"),
    ],
    indirect=["damaged"],
)
def test_merge_says_which_marker_is_not_one_of_its_stores_blocks_and_why(damaged, why, tmp_path):
    result = invoke(["merge", damaged, "--out", tmp_path / "merged"])
    assert result.exit_code == 2, result.output
    line = _one_line(result)
    assert line.startswith(f"error: {damaged / 'done'}/block_00000") and why in line, line


@pytest.mark.parametrize("command", ["export", "plot", "merge"])
def test_a_finished_store_whose_num_blocks_is_not_its_grids_is_refused(command, tmp_path):
    """Every block is there, but the attribute that counts them says 3: the store's
    attributes are not its own, and are not used."""
    from .test_outputs import fake_sweep_dir

    swept = fake_sweep_dir(tmp_path / "swept")
    _set_attribute(swept, "num_blocks", 3)
    args = {
        "export": ["export", swept, tmp_path / "export.nc"],
        "plot": ["plot", swept, "--out", tmp_path / "figures"],
        "merge": ["merge", swept, "--out", tmp_path / "merged"],
    }[command]
    result = invoke(args)
    assert result.exit_code == 2, result.output
    line = _one_line(result)
    assert "num_blocks must be the 2 blocks of its grid, got 3" in line, line


def test_a_num_blocks_equal_to_the_count_but_not_an_integer_is_refused(tmp_path):
    """2.0 is not the integer the store's writer records (nor would `true` be for one block):
    an attribute of the wrong type was not written by a sweep."""
    from .test_outputs import fake_sweep_dir

    swept = fake_sweep_dir(tmp_path / "swept")
    _set_attribute(swept, "num_blocks", 2.0)
    result = invoke(["export", swept, tmp_path / "export.nc"])
    assert result.exit_code == 2, result.output
    line = _one_line(result)
    assert "num_blocks must be the 2 blocks of its grid, got 2.0" in line, line
    assert not (tmp_path / "export.nc").exists()


def test_a_resume_reruns_the_chunk_whose_marker_is_missing_not_one_of_the_same_block(tmp_path):
    """Two labelled bases of two chunks each: chunks 0 and 1 are base `a`'s blocks 0 and 1,
    chunks 2 and 3 base `b`'s. With chunk 2's marker gone, the resume runs that chunk (base
    `b`, block 0) alone, although base `a`'s block 0 is marked."""
    from robust_adp.app.sweep import _chunks, _tasks

    from .test_outputs import ARM

    spec = tmp_path / "bases.toml"
    spec.write_text(
        SWEEP.replace(f'base = "{ARM.as_posix()}"\n', "").replace(
            "[output]", f'[base]\na = "{ARM.as_posix()}"\nb = "{ARM.as_posix()}"\n[output]'
        )
    )
    out = tmp_path / "swept"
    ran = []

    def recorded(plan, block, devices=None):
        ran.append(block)
        return fake_run_block(plan, block, devices)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(_tasks, "run_block", recorded)
        patch.setattr(_chunks, "run_task", _tasks.run_task)
        _chunks.run_sweep(spec, out, echo=lambda message: None)
        assert ran == [0, 1, 0, 1]
        assert json.loads(_marker(out, 2).read_text())["base"] == "b"
        _marker(out, 2).unlink()
        ran.clear()
        results = _chunks.run_sweep(spec, out, echo=lambda message: None)
    assert ran == [0]
    assert json.loads(_marker(out, 2).read_text())["base"] == "b"
    assert set(results["status"].values.ravel().astype(str)) == {"ok"}
