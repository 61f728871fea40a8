"""Sweeps on a Dask cluster (`dask.distributed`): every block is one task.

From a spec, a task is a `BlockTask` (plain data) that a worker runs with `run_task`, writing
its own region of the shared store and its marker; from Python (`sweep(..., client=...)`) a
task runs one block of the `SweepPlan` and returns its arrays. Either way a block runs on the
worker's local JAX devices. A worker that dies mid-task has its task run again by the
scheduler elsewhere (up to `distributed.scheduler.allowed-failures` times), and a task that
raises is retried twice.

`JaxWorkerSetup` prepares each worker as the command line prepares itself: float64, the
number of CPU devices (an XLA flag, which takes effect only before the worker first uses
JAX), NaN instead of host callbacks for Equinox's runtime checks, and the compilation cache.
"""

import contextlib
import dataclasses
import os

import numpy as np
from distributed import WorkerPlugin

from ...engine import with_cpu_devices
from .._cache import configure

RETRIES = 2


def parse_address(text: str, *, force: bool = False) -> tuple[str, object]:
    """`("local", N)` for `local:N`, else `("address", text)`; `ValueError` (one line, naming
    `--dask`) for an empty address or a bad worker count: one of more workers than this
    machine has cores too, unless `force`."""
    if text.startswith("local:"):
        count = text.removeprefix("local:")
        if not count.isdigit() or int(count) < 1:
            raise ValueError(f"--dask {text!r}: local:N needs a positive number of workers N")
        cores = os.cpu_count() or 1
        if int(count) > cores and not force:
            raise ValueError(
                f"--dask {text!r}: more workers than the {cores} cores of this machine; "
                f"use at most local:{cores}, or add --force-workers"
            )
        return "local", int(count)
    if not text.strip():
        raise ValueError("--dask: give a scheduler address (tcp://host:8786) or local:N")
    return "address", text


class JaxWorkerSetup(WorkerPlugin):
    """Runs `configure(**options)` on every worker, as it joins."""

    name = "robust-adp-jax"

    def __init__(self, **options):
        self.options = options

    def setup(self, worker):
        configure(**self.options)


@contextlib.contextmanager
def dask_client(
    address: str, *, cpu_devices=None, equinox_errors=None, cache=None, force_workers=False
):
    """A `distributed.Client` for `address` (`local:N`: a new `LocalCluster` of N worker
    processes with one thread each, each splitting its share of the cores into CPU devices
    unless `cpu_devices` says how many; at most one per core unless `force_workers`), its
    workers prepared by `configure`; closed (with the local cluster) at the end of the
    block. `OSError` where no scheduler answers."""
    from distributed import Client, LocalCluster

    kind, value = parse_address(address, force=force_workers)
    cluster = None
    if kind == "local":
        per_worker = cpu_devices or max(1, (os.cpu_count() or 1) // value)
        env = {"XLA_FLAGS": with_cpu_devices(os.environ.get("XLA_FLAGS", ""), per_worker)}
        cluster = LocalCluster(
            n_workers=value, threads_per_worker=1, processes=True, env=env, dashboard_address=":0"
        )
        client = Client(cluster)
    else:
        client = Client(value, timeout="30s")
    try:
        options = {"cpu_devices": cpu_devices, "equinox_errors": equinox_errors, "cache": cache}
        client.register_plugin(JaxWorkerSetup(**options))
        yield client
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


class WorkerFailed(RuntimeError):
    """A block's task failed on every try; `str(error)` says which and why, in one line."""


def _gathered(futures, on_done):
    from distributed import as_completed

    for future in as_completed(futures):
        try:
            result = future.result()
        except Exception as error:
            from .._atomic import WriteFailed
            from ._spec import SpecError

            if isinstance(error, SpecError | WriteFailed):  # one line each, said as they are
                raise
            first = str(error).strip().splitlines()[0] if str(error).strip() else ""
            raise WorkerFailed(
                f"{futures[future]}: failed on the cluster ({type(error).__name__}: {first})"
            ) from None
        on_done(result)


def run_tasks_on(client, tasks, on_done) -> None:
    """Run every `BlockTask` of `tasks` on `client`'s workers; `on_done(summary)` as each
    finishes (in the order they finish)."""
    from ._tasks import run_task

    futures = {
        client.submit(run_task, task, pure=False, retries=RETRIES): f"chunk {task.number + 1}"
        for task in tasks
    }
    _gathered(futures, on_done)


def _portable(plan):
    """`plan` with its loop's arrays as NumPy arrays, which a worker turns into JAX arrays of
    the same type (float64) once its JAX is configured."""
    import equinox as eqx
    import jax

    loop = jax.tree.map(lambda x: np.asarray(x) if eqx.is_array(x) else x, plan.loop)
    return dataclasses.replace(plan, loop=loop)


def _run_block_here(plan, block):
    from ...sweep import run_block

    return block, run_block(plan, block)


def run_blocks_on(client, plan, blocks) -> dict:
    """`{block: (results, reasons)}` of `run_block` for each of `blocks`, each a task on
    `client`'s workers (their local devices)."""
    client.register_plugin(JaxWorkerSetup())
    shipped = client.scatter(_portable(plan), broadcast=True, hash=False)
    futures = {
        client.submit(_run_block_here, shipped, k, pure=False, retries=RETRIES): f"block {k}"
        for k in blocks
    }
    out = {}
    _gathered(futures, lambda pair: out.__setitem__(*pair))
    return out
