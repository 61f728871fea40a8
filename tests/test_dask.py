"""Sweeps on a Dask cluster: a LocalCluster of two worker processes gives the dataset of the
same sweep in this process, from a spec (tasks writing their own regions of the store) and
from Python (tasks returning their arrays), and still does when a worker is killed mid-sweep.

Each worker has one CPU device, and the in-process reference runs on one device too, so that
every block is the same compiled call on the same rows: the datasets are equal to the bit
(measured: a largest difference of 0.0 in every variable)."""

import os
import signal
import textwrap
import threading
import time

import jax
import numpy as np
import pytest
import xarray as xr
from click.testing import CliRunner

import robust_adp as radp
from robust_adp.app import sweep_dataset
from robust_adp.app.cli import main
from robust_adp.app.config import load_config
from robust_adp.app.sweep import run_sweep
from robust_adp.app.sweep._dask import dask_client

from .conftest import CONFIGS

ARM = CONFIGS / "arm_rise.toml"
BETAS = [2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0]
# One variant per chunk, so that the kill below lands between chunks; 1 s of the arm each.
SPEC = f"""
name = "on_dask"
base = "{ARM}"
set = ["sim.t1=1.0"]
chunk_size = 1

[[axis]]
path = "controller.beta"
values = {BETAS}
"""


@pytest.mark.parametrize(
    "address, words",
    [("local:0", "local:N needs a positive number"), ("", "give a scheduler address")],
)
def test_a_bad_dask_address_is_one_line_before_anything_runs(tmp_path, address, words):
    spec = tmp_path / "spec.toml"
    spec.write_text(textwrap.dedent(SPEC))
    out = tmp_path / "out"
    result = CliRunner().invoke(main, ["sweep", str(spec), "--out", str(out), "--dask", address])
    assert result.exit_code == 2, result.output
    assert result.output.startswith("error: --dask") and words in result.output
    assert len(result.output.splitlines()) == 1 and not out.exists()


@pytest.fixture(scope="module")
def client():
    with dask_client("local:2") as client:
        client.wait_for_workers(2)
        yield client


@pytest.fixture(scope="module")
def spec(tmp_path_factory):
    path = tmp_path_factory.mktemp("dask") / "spec.toml"
    path.write_text(textwrap.dedent(SPEC))
    return path


@pytest.fixture(scope="module")
def in_process(spec):
    return run_sweep(
        spec, spec.parent / "here", devices=jax.local_devices()[:1], echo=lambda m: None
    )


def assert_same(got: xr.Dataset, expected: xr.Dataset) -> None:
    for name, variable in expected.data_vars.items():
        if variable.dtype.kind == "f":
            gap = np.nanmax(np.abs(got[name].values - variable.values))
            assert gap == 0.0, (name, gap)
    xr.testing.assert_identical(got.drop_attrs(), expected.drop_attrs())


@pytest.mark.slow
@pytest.mark.ci
def test_a_spec_sweep_on_two_workers_equals_the_in_process_one(client, spec, in_process):
    lines = []
    data = run_sweep(spec, spec.parent / "cluster", client=client, echo=lines.append)
    assert_same(data, in_process)
    assert data.attrs["fingerprint"] == in_process.attrs["fingerprint"]
    assert client.dashboard_link in lines[0]
    assert sum("variants/s, ETA" in line for line in lines) == len(BETAS)


@pytest.mark.slow
@pytest.mark.ci
def test_a_python_sweep_on_two_workers_equals_the_in_process_one(client):
    study = load_config(ARM, ["sim.t1=1.0"])
    axes = [radp.Grid("controller.beta", BETAS[:4])]
    options = dict(sim=study.sim, metrics=study.metrics, chunk_size=1)
    here = sweep_dataset(study.loop, axes, devices=jax.local_devices()[:1], **options)
    assert_same(sweep_dataset(study.loop, axes, client=client, **options), here)


@pytest.mark.slow
@pytest.mark.ci
def test_a_worker_killed_mid_sweep_has_its_chunk_rerun(client, spec, in_process):
    """SIGKILL to one worker process once a chunk is done: the scheduler runs its task on
    another worker (the nanny starts a new one), and the sweep ends with the same dataset."""
    out = spec.parent / "killed"
    outcome = {}

    def drive():
        outcome["data"] = run_sweep(spec, out, client=client, echo=lambda line: None)

    pids = set(client.run(os.getpid).values())
    driver = threading.Thread(target=drive)
    driver.start()
    deadline = time.time() + 240
    while not list((out / "done").glob("block_*.json")) and time.time() < deadline:
        time.sleep(0.02)
    victim = min(pids)
    os.kill(victim, signal.SIGKILL)
    done_at_kill = len(list((out / "done").glob("block_*.json")))
    driver.join(timeout=600)
    assert 1 <= done_at_kill < len(BETAS), "the kill must land mid-sweep"
    assert victim not in set(client.run(os.getpid).values())
    assert_same(outcome["data"], in_process)


def test_local_workers_up_to_the_cores_are_accepted_and_one_more_needs_force(monkeypatch):
    from robust_adp.app.sweep._dask import parse_address

    monkeypatch.setattr("os.cpu_count", lambda: 4)
    assert parse_address("local:4") == ("local", 4)
    with pytest.raises(ValueError, match="more workers than the 4 cores"):
        parse_address("local:5")
    assert parse_address("local:5", force=True) == ("local", 5)
