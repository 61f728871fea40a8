"""A block of a sweep's results as a labelled, grid-shaped `xarray.Dataset`.

The per-variant outputs of the engine (metrics, counts, status, final weights, sensitivities,
kept states; one row per variant of the block) are reshaped onto the block's region of the
grid, with the swept values as coordinates and the CF attributes of `_metadata`.
"""

import dataclasses

import jax
import numpy as np

from ...sweep import SCALAR_METRICS, STATUS, WEIGHTS, SweepGrid
from ._metadata import apply_attributes


@dataclasses.dataclass(frozen=True)
class ResultsLayout:
    """What every block of one sweep holds besides its values: the grid, the times of kept
    states (None: none kept), the names of the swept parameters (for sensitivities), the
    attributes of each variable (`_metadata.result_attributes`), the channel dimensions of
    each kept state (`channel_layout`) and the label coordinates of those dimensions."""

    grid: SweepGrid
    times: np.ndarray | None
    parameters: tuple[str, ...]
    attributes: dict
    channels: dict = dataclasses.field(default_factory=dict)
    labels: dict = dataclasses.field(default_factory=dict)


def channel_layout(loop) -> tuple[dict[str, tuple[str, ...]], dict[str, tuple]]:
    """`(channels, labels)`: the channel dimensions of each kept state `trajectory.<leaf>`
    and the label coordinate of each such dimension, named as in `trajectory.nc` (the
    dimensions the components declare, `joint`, `axis`, `weight`, ..., shared by the states
    of one meaning; `<variable>_dimK` for a state whose component declares none)."""
    import equinox as eqx

    from .._run import ChannelLayout, named_leaves, observables
    from ..observables import Observables

    declared = Observables(observables(loop))
    layout = ChannelLayout()
    channels = {}
    for name, leaf in named_leaves(eqx.filter_eval_shape(loop.init), "state"):
        variable = "trajectory." + name.removeprefix("state.")
        channels[variable] = tuple(layout.channel_dims(variable, leaf.shape, declared[name]))
    return channels, layout.coords


def weight_dimensions(results: dict) -> dict[str, str]:
    """The dimension of each kind of final weights: `weight` where the critic's and the
    actor's are the same size (one index for both and the ideal weights), else their own."""
    sizes = {key: np.shape(results[key])[-1] for key in WEIGHTS if key in results}
    if len(set(sizes.values())) <= 1:
        return dict.fromkeys(sizes, "weight")
    return {key: key.removeprefix("final_").removesuffix("s") for key in sizes}


def grid_coordinates(grid: SweepGrid, region: dict[str, slice] | None = None) -> dict:
    """The coordinates of the grid (of `region` of it): every swept value along its dimension,
    and `sample` numbered from 0."""
    region = region or {name: slice(None) for name in grid.names}
    coords = {}
    for dimension in grid.dimensions:
        if dimension.kind == "sample":
            numbers = np.arange(dimension.size)[region[dimension.name]]
            coords["sample"] = ("sample", numbers)
    for name, (dimension, values) in grid.coordinates().items():
        coords[name] = (dimension, values[region[dimension]])
    return coords


def results_dataset(layout: ResultsLayout, region: dict[str, slice], results: dict, reasons):
    """The dataset of the variants in `region` (one `results` row each, C order over the
    region): metrics NaN where the status is not `ok`, `status` and `invalid_reason` as
    strings, weights on `weight`, sensitivities on `parameter`, states on `time`."""
    import xarray as xr  # slow to import, and not needed to define or run a sweep

    grid = layout.grid
    dims = grid.names
    shape = tuple(
        len(range(*region[name].indices(n))) for name, n in zip(dims, grid.shape, strict=True)
    )

    def on_grid(value):
        value = np.asarray(value)
        return value.reshape(*shape, *value.shape[1:])

    status = np.where(reasons != "", STATUS.index("invalid"), results["status"])
    good = status == 0
    data = {}
    for key in SCALAR_METRICS:
        if key in results:
            data[key] = (dims, on_grid(np.where(good, results[key].astype(float), np.nan)))
    for key in ("num_steps", "num_events"):
        data[key] = (dims, on_grid(results[key]))
    coords = grid_coordinates(grid, region)

    def label_coordinate(dimension, size):
        """The dimension's labels where the layout has `size` of them, else `0, 1, ...`."""
        labelled = layout.labels.get(dimension)
        if labelled is not None and len(labelled[1]) == size:
            return (dimension, np.array(labelled[1], dtype=object), labelled[2])
        return (dimension, np.arange(size))

    for key, dimension in weight_dimensions(results).items():
        value = np.where(good[:, None], results[key], np.nan)
        data[key] = ((*dims, dimension), on_grid(value))
        coords[dimension] = label_coordinate(dimension, value.shape[-1])
    if "trajectory" in results:
        for path, leaf in jax.tree_util.tree_flatten_with_path(results["trajectory"])[0]:
            name = "trajectory." + jax.tree_util.keystr(path, simple=True, separator=".")
            extra = layout.channels.get(name)
            if extra is None or len(extra) != np.ndim(leaf) - 2:
                extra = tuple(f"{name}_dim{k}" for k in range(1, np.ndim(leaf) - 1))
            data[name] = ((*dims, "time", *extra), on_grid(leaf))
            for dimension, size in zip(extra, np.shape(leaf)[2:], strict=True):
                if dimension not in coords:
                    coords[dimension] = label_coordinate(dimension, size)
        coords["time"] = ("time", layout.times)
    if "sensitivity" in results:
        coords["parameter"] = ("parameter", np.array(layout.parameters, dtype=object))
        for key, value in results["sensitivity"].items():
            value = np.where(good[:, None], value, np.nan)
            data[f"d_{key}"] = ((*dims, "parameter"), on_grid(value))
    data["status"] = (dims, on_grid(np.array([STATUS[c] for c in status], dtype=object)))
    data["invalid_reason"] = (dims, on_grid(np.asarray(reasons).astype(object)))
    return apply_attributes(xr.Dataset(data, coords=coords), layout.attributes)
