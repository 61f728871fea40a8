"""A sweep's outputs as a labelled `xarray.Dataset`: the grid's dimensions, the swept values
as coordinates, CF units and long names, and the provenance; and `sweep_dataset`, the sweep
of `robust_adp.sweep` labelled, from this process or on a Dask cluster."""

import json
from collections.abc import Sequence

import jax

from ...sweep import SweepPlan, SweepResults, collect, plan_sweep
from .._provenance import provenance_attrs
from ..observables import CONVENTIONS
from ._metadata import result_attributes
from ._results import ResultsLayout, channel_layout, results_dataset


def results_layout(plan: SweepPlan) -> ResultsLayout:
    """What every block of the sweep of `plan` holds besides its values: the grid, the kept
    states' times, the swept values' names, each variable's attributes and channels."""
    channels, labels = channel_layout(plan.loop)
    attributes = result_attributes(plan.loop, plan.options.metrics, plan.grid.dimensions)
    return ResultsLayout(plan.grid, plan.times, plan.parameters, attributes, channels, labels)


def block_dataset(plan: SweepPlan, block: int | None, results: dict, reasons, layout=None):
    """The dataset of block `block` (None: of the whole grid) from its `run_block` outputs,
    with the ideal weights and the sweep's attributes (`layout`: `results_layout(plan)`)."""
    layout = results_layout(plan) if layout is None else layout
    grid = plan.grid
    region = (
        {name: slice(0, n) for name, n in zip(grid.names, grid.shape, strict=True)}
        if block is None
        else grid.region(block)
    )
    dataset = results_dataset(layout, region, results, reasons)
    if plan.ideal_weights is not None and "weight" in dataset.dims:
        dataset["ideal_weights"] = (
            "weight",
            plan.ideal_weights,
            layout.attributes["ideal_weights"],
        )
    dataset.attrs.update(sweep_attributes(plan))
    return dataset


def sweep_attributes(plan: SweepPlan, seed_key: str = "MonteCarlo.seed") -> dict[str, str | int]:
    """The global attributes of a sweep's results: conventions, what the axes are, the Monte
    Carlo seed (also among the provenance, under `seed_key`) and the provenance
    (`_provenance.provenance_attrs`)."""
    grid = [d.name for d in plan.grid.dimensions if d.kind != "sample"]
    random = [n for d in plan.grid.dimensions if d.kind == "sample" for n in d.coordinates]
    attrs = {
        "Conventions": CONVENTIONS,
        "source": "robust-adp sweep",
        "grid_axes": json.dumps(grid),
        "random_axes": json.dumps(random),
    }
    if plan.seed is not None:
        attrs["monte_carlo_seed"] = int(plan.seed)
    seeds = None if plan.seed is None else {seed_key: int(plan.seed)}
    return attrs | provenance_attrs(seeds)


def labelled(results: SweepResults):
    """`results` as an `xarray.Dataset` on the grid's dimensions (of the block's region for
    one block): the swept values as coordinates, the metrics (NaN where the status is not
    `ok`), step and event counts, `status` and `invalid_reason`, the final weights on
    `weight` (labelled by the basis terms), each with `units` and `long_name`."""
    return block_dataset(results.plan, results.block, results.outputs, results.invalid_reason)


def sweep_dataset(
    loop,
    axes: Sequence,
    *,
    devices: Sequence[jax.Device] | None = None,
    block: int | None = None,
    client=None,
    **options,
):
    """`robust_adp.sweep(loop, axes, **options)` as a labelled dataset (`labelled`).

    `client`: a `dask.distributed.Client`; each block then runs as a task on a worker (on its
    local devices), and the arrays come back to this process."""
    if client is None:
        from ...sweep import sweep

        return labelled(sweep(loop, axes, devices=devices, block=block, **options))
    plan = plan_sweep(loop, axes, **options)
    if block is not None:
        plan.grid.region(block)  # checks the number
    blocks = list(range(plan.grid.num_blocks)) if block is None else [block]
    from ._dask import run_blocks_on

    return labelled(collect(plan, block, run_blocks_on(client, plan, blocks)))
