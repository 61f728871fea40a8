"""The unit of work of a sweep from a spec: one block of one base, run and stored.

A `BlockTask` is plain data (paths, strings, integers), so it can be sent to another process
or host as it is. `run_task` reads the spec (once per process), runs the block with the
engine of `sweep`, writes its region of the store and then its marker, and returns a small
summary. The command line calls it in a loop, or submits the same tasks to Dask.
"""

import dataclasses
import time
from pathlib import Path

import numpy as np

from ... import phases
from ...sweep import MAX_VARIANTS, invalid_reason, plan_sweep, run_block, variant_count
from ._labelled import block_dataset
from ._spec import SpecError, base_suffix, check_axes, fingerprint, read_spec, spec_axes
from ._store import read_attributes, write_block
from ._summary import STATUS


@dataclasses.dataclass(frozen=True)
class BlockTask:
    """Block `block` of base `base` (the block's number in that base's grid), to be stored as
    block `number` of the sweep directory `out`, for the spec at `spec` (an absolute path)
    with the `--set` `overrides`."""

    spec: str
    overrides: tuple[str, ...]
    out: str
    base: str
    block: int
    number: int


@dataclasses.dataclass(frozen=True)
class Prepared:
    """A spec read and planned: the spec, its studies, one `SweepPlan` per base, and the
    fingerprint of the whole."""

    spec: object
    studies: dict
    plans: dict
    digest: str

    @property
    def labelled(self) -> bool:
        """Whether the bases are labelled (a `[base]` table): a `base` dimension."""
        return isinstance(self.spec.base, dict)


def _check_decimate(spec, studies) -> None:
    """`decimate` must divide every base's output steps (checked before any variant is drawn)."""
    for label, study in studies.items():
        sim = study.sim
        steps = round((sim.t1 - sim.t0) / sim.output_dt)
        decimate = spec.output.decimate
        if spec.output.trajectories and steps % decimate:
            raise SpecError(
                f"base {label!r}: output.decimate: must divide the {steps} output steps "
                f"(sim.output_dt = {sim.output_dt:g}), got {decimate}"
            )


def _check_some_variant_valid(plans) -> None:
    """Some variant of each base must pass the checks of the Modules its values set
    (`_variant_checks.invalid_reason`; the invalid ones are flagged, not run), checked on the
    plan's own table before anything is written."""
    for label, plan in plans.items():
        first = ""
        for row in plan.grid.values:
            reason = invalid_reason(plan.loop, plan.paths, row)
            if not reason:
                break
            first = first or reason
        else:
            raise SpecError(f"base {label!r}: every variant is invalid, e.g. {first}")


# Variants per base beyond which `prepare` says that it is drawing them (seconds or more).
ANNOUNCED_VARIANTS = 10**6


def prepare(spec_path, overrides=(), echo=None) -> Prepared:
    """Read the spec, check it against every base (axes, `decimate`, some valid variant) and
    plan each base's sweep (`plan_sweep`); `SpecError` (one line) for anything refused.
    Float64 must be on. `echo`: where to say, for more than `ANNOUNCED_VARIANTS` variants,
    that they are being drawn and checked."""
    spec, studies = read_spec(spec_path, list(overrides))
    count = variant_count(spec_axes(spec))
    if echo is not None and ANNOUNCED_VARIANTS < count <= MAX_VARIANTS:
        echo(f"sweep {spec.name}: drawing and checking {count:.3g} variants per base ...")
    check_axes(spec, studies)
    _check_decimate(spec, studies)
    axes = spec_axes(spec)
    plans = {}
    for label, study in studies.items():
        try:
            plans[label] = plan_sweep(
                study.loop,
                axes,
                sim=study.sim,
                metrics=study.metrics,
                chunk_size=spec.chunk_size,
                stepping=spec.stepping,
                sensitivities=spec.output.sensitivities,
                trajectories=spec.output.trajectories,
                decimate=spec.output.decimate,
            )
        except ValueError as error:
            message = str(error).splitlines()[0]
            raise SpecError(f"axis {message}{base_suffix(label, studies)}") from None
    _check_some_variant_valid(plans)
    return Prepared(spec, studies, plans, fingerprint(spec, studies))


# The specs this process has read, by (absolute path, overrides): a task of a sweep this
# process laid out, or an earlier task's, does not read and build its spec again.
_READ: dict[tuple[str, tuple[str, ...]], Prepared] = {}


def remember(spec_path, overrides, prepared: Prepared) -> None:
    """Keep `prepared` (just read from `spec_path`) for this process's tasks of that spec."""
    if len(_READ) >= 4:
        _READ.pop(next(iter(_READ)))
    _READ[(str(Path(spec_path).absolute()), tuple(overrides))] = prepared


def _prepared(spec_path: str, overrides: tuple[str, ...], fresh: bool = False) -> Prepared:
    key = (spec_path, overrides)
    if fresh or key not in _READ:
        remember(spec_path, overrides, prepare(spec_path, overrides))
    return _READ[key]


def run_task(task: BlockTask, devices=None) -> dict:
    """Run `task`'s block on `devices` (default all local ones), write it into the store and
    its marker; returns `{"number", "base", "block", "variants", "status", "seconds"}`.

    Raises `SpecError` where the spec or a base config no longer gives the sweep the store was
    laid out for (edited since)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    began = time.perf_counter()
    out = Path(task.out)
    expected = read_attributes(out).get("fingerprint")
    prepared = _prepared(task.spec, tuple(task.overrides))
    if prepared.digest != expected:
        # This process may have read the spec for an earlier sweep of the same path.
        prepared = _prepared(task.spec, tuple(task.overrides), fresh=True)
    if prepared.digest != expected:
        raise SpecError(
            f"{task.spec}: the spec or a base config changed since {out} was laid out; "
            "rerun the sweep"
        )
    plan = prepared.plans[task.base]
    try:
        results, reasons = run_block(plan, task.block, devices)
    except ValueError as error:
        raise SpecError(f"base {task.base!r}: {str(error).splitlines()[0]}") from None
    dataset = block_dataset(plan, task.block, results, reasons).drop_vars(
        ["ideal_weights"], errors="ignore"
    )
    region = plan.grid.region(task.block)
    if prepared.labelled:
        index = list(prepared.plans).index(task.base)
        dataset = dataset.expand_dims("base")
        region = {"base": slice(index, index + 1), **region}
    status = dataset["status"].values.astype(str)
    summary = {
        "number": task.number,
        "base": task.base,
        "block": task.block,
        "variants": int(status.size),
        "status": {s: int(np.sum(status == s)) for s in STATUS if np.any(status == s)},
    }
    summary["seconds"] = time.perf_counter() - began
    phases.enter("writing", "the chunks", shown=False)
    write_block(out, dataset, region, summary)
    return summary
