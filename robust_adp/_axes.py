"""Axes of a batch of variants of one loop: grids, zipped grids and seeded Monte Carlo draws.

Every axis names a numeric leaf of the loop by a dotted path (`"controller.ks0"`,
`"plant.zeta.0"`); a scalar value into a vector or matrix leaf sets every element. `variants`
expands axes into one table of values (variants x parameters) and the resolved `LeafPath`s;
`apply` puts one row of it into the loop (under `jax.vmap` for all rows at once).
"""

import dataclasses
import math
from collections.abc import Iterable
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np

from ._custom_types import Array, PyTree
from ._leaf_path import LeafPath, leaf_path

# The most variants one batch describes: its table of values alone is this many rows.
MAX_VARIANTS = 10**8


@dataclasses.dataclass(frozen=True)
class Grid:
    """One axis over `values` (a product with the other grid axes)."""

    path: str
    values: tuple[float, ...]
    name: str | None = None

    def __post_init__(self):
        object.__setattr__(self, "values", tuple(float(v) for v in np.ravel(self.values)))
        if not self.values:
            raise ValueError(f"{self.label}: values is empty")
        if not np.all(np.isfinite(self.values)):
            bad = next(v for v in self.values if not np.isfinite(v))
            raise ValueError(f"{self.label}: values must be finite, got {bad}")

    @property
    def label(self) -> str:
        return self.name or self.path


@dataclasses.dataclass(frozen=True)
class Zip:
    """Grid axes that vary together (equal lengths): one factor of the product, one dimension
    of the results named `name` (default: the members' names joined by `_`)."""

    axes: tuple[Grid, ...]
    name: str | None = None

    def __post_init__(self):
        object.__setattr__(self, "axes", tuple(self.axes))
        lengths = [len(a.values) for a in self.axes]
        if not self.axes or len(set(lengths)) != 1:
            raise ValueError(
                f"zip of {[a.label for a in self.axes]}: axes need equal lengths, got {lengths}"
            )


@dataclasses.dataclass(frozen=True)
class Uniform:
    """A Monte Carlo parameter drawn uniformly from `[low, high]`."""

    path: str
    low: float
    high: float
    name: str | None = None

    def __post_init__(self):
        if not self.low <= self.high:
            raise ValueError(f"{self.name or self.path}: uniform needs low <= high")

    def draw(self, rng, samples, base) -> np.ndarray:
        return rng.uniform(self.low, self.high, size=samples)


@dataclasses.dataclass(frozen=True)
class LogUniform:
    """A Monte Carlo parameter whose logarithm is uniform: `exp(U(log low, log high))`, for a
    positive value spanning decades (a threshold, a gain)."""

    path: str
    low: float
    high: float
    name: str | None = None

    def __post_init__(self):
        if not 0 < self.low <= self.high:
            raise ValueError(f"{self.name or self.path}: loguniform needs 0 < low <= high")

    def draw(self, rng, samples, base) -> np.ndarray:
        return np.exp(rng.uniform(np.log(self.low), np.log(self.high), size=samples))


@dataclasses.dataclass(frozen=True)
class Normal:
    """A Monte Carlo parameter drawn from `N(mean, std^2)`."""

    path: str
    mean: float
    std: float
    name: str | None = None

    def __post_init__(self):
        if not self.std >= 0:
            raise ValueError(f"{self.name or self.path}: normal needs std >= 0")

    def draw(self, rng, samples, base) -> np.ndarray:
        return rng.normal(self.mean, self.std, size=samples)


@dataclasses.dataclass(frozen=True)
class Percent:
    """A Monte Carlo parameter uniform within +/- `percent` % of the loop's own value."""

    path: str
    percent: float
    name: str | None = None

    def __post_init__(self):
        if not self.percent > 0:
            raise ValueError(f"{self.name or self.path}: percent must be positive")

    def draw(self, rng, samples, base) -> np.ndarray:
        if np.ndim(base) != 0:
            raise ValueError(
                f"{self.name or self.path}: percent needs a scalar leaf (e.g. {self.path}.0)"
            )
        return float(base) * (1 + rng.uniform(-1, 1, size=samples) * self.percent / 100)


@dataclasses.dataclass(frozen=True)
class MonteCarlo:
    """`samples` seeded draws of `params` (a product with the grid factors)."""

    samples: int
    params: tuple[Uniform | LogUniform | Normal | Percent, ...]
    seed: int = 0

    def __post_init__(self):
        object.__setattr__(self, "params", tuple(self.params))
        if not (isinstance(self.samples, int) and self.samples > 0):
            raise ValueError(f"monte carlo: samples must be a positive integer, got {self.samples}")
        if not self.params:
            raise ValueError("monte carlo: needs at least one parameter")


Axis = Grid | Zip | MonteCarlo


def _label(item) -> str:
    return item.name or item.path


def labels(axes: list[Axis]) -> list[str]:
    """The parameters' names, in the column order of `variants`."""
    out = []
    for axis in axes:
        if isinstance(axis, Grid):
            out.append(axis.label)
        elif isinstance(axis, Zip):
            out += [a.label for a in axis.axes]
        else:
            out += [_label(p) for p in axis.params]
    return out


def short_name(path: str) -> str:
    """The name of a swept leaf whose axis gives none: the last attribute of `path`, then its
    element indices (`"controller.ks0"`: `ks0`, `"plant.zeta.0"`: `zeta_0`)."""
    parts = path.split(".")
    indices = []
    while len(parts) > 1 and parts[-1].isdigit():
        indices.insert(0, parts.pop())
    return "_".join([parts[-1], *indices])


def _short(item) -> str:
    return item.name or short_name(item.path)


@dataclasses.dataclass(frozen=True)
class Dimension:
    """One dimension of a batch's results: a grid axis, a zip group or the Monte Carlo
    samples. `coordinates` names the parameters that vary along it (columns of the table of
    `variants`, in order), `paths` their leaves."""

    name: str
    size: int
    coordinates: tuple[str, ...]
    paths: tuple[str, ...]
    kind: Literal["grid", "zip", "sample"]


def dimensions(axes: list[Axis], reserved: Iterable[str] = ()) -> list[Dimension]:
    """The dimensions of the results of `axes`, one per factor in the order given: a grid axis
    is named by its `name` or its leaf (`short_name`), a zip group by its `name`, the Monte
    Carlo draws are `sample`, with the drawn values as coordinates named like grid axes.
    Raises `ValueError` (one line) where two of these names are equal or one is in
    `reserved` (the names of the results' own variables)."""
    out = []
    for axis in axes:
        if isinstance(axis, Grid):
            name = _short(axis)
            out.append(Dimension(name, len(axis.values), (name,), (axis.path,), "grid"))
        elif isinstance(axis, Zip):
            members = tuple(_short(a) for a in axis.axes)
            paths = tuple(a.path for a in axis.axes)
            name = axis.name or "_".join(members)
            out.append(Dimension(name, len(axis.axes[0].values), members, paths, "zip"))
        else:
            members = tuple(_short(p) for p in axis.params)
            paths = tuple(p.path for p in axis.params)
            out.append(Dimension("sample", axis.samples, members, paths, "sample"))
    owners: dict[str, str] = {}
    reserved = set(reserved)
    for dimension in out:
        named = [(dimension.name, "/".join(dimension.paths))]
        if dimension.kind != "grid":
            named += list(zip(dimension.coordinates, dimension.paths, strict=True))
        for name, path in named:
            if name in owners:
                raise ValueError(
                    f"{name}: names two axes ({owners[name]} and {path}); set `name` on one of them"
                )
            if name in reserved:
                raise ValueError(
                    f"{name}: axis {path} is named like a variable of the results; set `name` "
                    "to another name"
                )
            owners[name] = path
    return out


def variants(loop: PyTree, axes: list[Axis]) -> tuple[list[str], list[LeafPath], np.ndarray]:
    """`(names, paths, values)`: every combination of the axes, `values[i, j]` the value of
    parameter `j` in variant `i`. Grid factors (a zip counts as one) form a product in the order
    given, the Monte Carlo samples vary fastest. Raises `ValueError` naming a bad path."""
    names = labels(axes)
    duplicate = sorted({n for n in names if names.count(n) > 1})
    if duplicate:
        raise ValueError(f"{duplicate[0]}: appears twice among the axes")
    if variant_count(axes) > MAX_VARIANTS:
        raise ValueError(
            f"{names[0]}: the axes make {variant_count(axes):.3g} variants, more than the "
            f"{MAX_VARIANTS:.0e} one batch can hold; split it into several"
        )
    paths, factors = [], []
    for axis in axes:
        if isinstance(axis, Grid | Zip):
            members = (axis,) if isinstance(axis, Grid) else axis.axes
            paths += [leaf_path(loop, m.path) for m in members]
            factors.append(np.stack([np.asarray(m.values) for m in members], axis=1))
        else:
            resolved = [leaf_path(loop, p.path) for p in axis.params]
            rng = np.random.default_rng(axis.seed)
            columns = [
                p.draw(rng, axis.samples, np.asarray(r.get(loop)))
                for p, r in zip(axis.params, resolved, strict=True)
            ]
            paths += resolved
            factors.append(np.stack(columns, axis=1))
    for i, a in enumerate(paths):
        for j in range(i + 1, len(paths)):
            if a.overlaps(paths[j]):
                other = names[i] if names[i] == a.path else f"{names[i]} ({a.path})"
                raise ValueError(
                    f"{names[j]}: sets {paths[j].path}, which axis {other} also sets; one of "
                    "them would have no effect"
                )
    # The rows of the product in the order of `itertools.product` (the last factor fastest),
    # built a column block per factor (a loop over the rows took minutes for 1e7 samples).
    sizes = tuple(len(f) for f in factors)
    rows = np.empty((math.prod(sizes), len(names)))
    column = 0
    for k, factor in enumerate(factors):
        index = np.arange(len(factor)).reshape([-1 if j == k else 1 for j in range(len(sizes))])
        width = factor.shape[1]
        rows[:, column : column + width] = np.broadcast_to(factor[index], (*sizes, width)).reshape(
            -1, width
        )
        column += width
    return names, paths, rows


def variant_count(axes: list[Axis]) -> int:
    """How many variants `variants` makes of `axes`: the product of their lengths."""
    return math.prod(
        len(a.values) if isinstance(a, Grid) else len(a.axes[0].values) if isinstance(a, Zip)
        else a.samples
        for a in axes
    )  # fmt: skip


def apply(loop: PyTree, paths: list[LeafPath], row: Array) -> PyTree:
    """`loop` with parameter `j` set to `row[j]` (traced values allowed)."""
    for j, path in enumerate(paths):
        loop = path.set(loop, row[j])
    return loop


def stacked(loop: PyTree, paths: list[LeafPath], values) -> PyTree:
    """The loops of all rows of `values`, stacked along a leading axis."""
    return jax.vmap(lambda row: apply(loop, paths, row))(jnp.asarray(values))
