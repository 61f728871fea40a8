"""The TOML tables that describe axes of variants (`[[axis]]`, `[monte_carlo]`), shared by
sweep specs and the scenarios of tuning specs, and read into the axes of `robust_adp.sweep`."""

from typing import Annotated

import numpy as np
import pydantic
from pydantic import BaseModel, ConfigDict, Field, model_validator

from ..sweep import (
    MAX_VARIANTS,
    Axis,
    Grid,
    LogUniform,
    MonteCarlo,
    Normal,
    Percent,
    Uniform,
    Zip,
)


class StrictTable(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


# Numbers as TOML writes them: a quoted "0.5" or a boolean is refused, not converted.
Number = Annotated[float, pydantic.Strict()]
Integer = Annotated[int, pydantic.Strict()]
Count = Annotated[int, pydantic.Strict(), Field(gt=0, le=MAX_VARIANTS)]


def one_line(error: pydantic.ValidationError) -> str:
    """The first problem of a spec as `key.path: message`."""
    first = error.errors()[0]
    where = ".".join(str(p) for p in first["loc"])
    message = first["msg"].removeprefix("Value error, ")
    if first["type"] == "extra_forbidden":
        message = "unknown key"
    elif first["type"] == "missing":
        message = "missing required key"
    return f"{where}: {message}" if where else message


class AxisTable(StrictTable):
    """One grid axis: exactly one of `values`, `linspace = [start, stop, num]`,
    `logspace = [start, stop, num]` (decades, like numpy). Axes sharing a `zip` group vary
    together (equal lengths); the groups and the other axes form a product."""

    path: str
    values: list[Number] | None = None
    linspace: tuple[Number, Number, Count] | None = None
    logspace: tuple[Number, Number, Count] | None = None
    zip: str | None = None
    name: str | None = None

    @model_validator(mode="after")
    def _one_source(self):
        given = [k for k in ("values", "linspace", "logspace") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError("give exactly one of values, linspace, logspace")
        if self.values is not None and len(self.values) == 0:
            raise ValueError("values is empty")
        return self

    def axis(self) -> Grid:
        if self.values is not None:
            values = np.asarray(self.values, dtype=float)
        elif self.linspace is not None:
            values = np.linspace(*self.linspace[:2], self.linspace[2])
        else:
            with np.errstate(over="ignore"):  # an overflow is reported by `Grid`
                values = np.logspace(*self.logspace[:2], self.logspace[2])
        return Grid(self.path, tuple(values), self.name)


class RandomParamTable(StrictTable):
    """A Monte Carlo parameter: exactly one of `uniform = [low, high]`,
    `loguniform = [low, high]` (its logarithm uniform, 0 < low), `normal = [mean, std]`,
    `percent = p` (uniform within +/- p % of the base value)."""

    path: str
    uniform: tuple[Number, Number] | None = None
    loguniform: tuple[Number, Number] | None = None
    normal: tuple[Number, Number] | None = None
    percent: Annotated[Number, Field(gt=0)] | None = None
    name: str | None = None

    @model_validator(mode="after")
    def _one_distribution(self):
        kinds = ("uniform", "loguniform", "normal", "percent")
        given = [k for k in kinds if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError("give exactly one of uniform, loguniform, normal, percent")
        if self.normal is not None and self.normal[1] < 0:
            raise ValueError("normal std must be non-negative")
        if self.uniform is not None and self.uniform[1] < self.uniform[0]:
            raise ValueError("uniform needs low <= high")
        if self.loguniform is not None and not 0 < self.loguniform[0] <= self.loguniform[1]:
            raise ValueError("loguniform needs 0 < low <= high")
        return self

    def axis(self) -> Uniform | LogUniform | Normal | Percent:
        if self.uniform is not None:
            return Uniform(self.path, *self.uniform, self.name)
        if self.loguniform is not None:
            return LogUniform(self.path, *self.loguniform, self.name)
        if self.normal is not None:
            return Normal(self.path, *self.normal, self.name)
        return Percent(self.path, self.percent, self.name)


class MonteCarloTable(StrictTable):
    samples: Count
    seed: Annotated[int, pydantic.Strict(), Field(ge=0)] = 0  # NumPy's seeds are non-negative
    param: list[RandomParamTable] = Field(min_length=1)


class AxesTables(StrictTable):
    """`[[axis]]` grid axes and an optional `[monte_carlo]` table."""

    axis: list[AxisTable] = []
    monte_carlo: MonteCarloTable | None = None

    @model_validator(mode="after")
    def _unique_names(self):
        names = self.names()
        duplicate = {n for n in names if names.count(n) > 1}
        if duplicate:
            raise ValueError(f"axis {sorted(duplicate)[0]!r} appears twice")
        return self

    def names(self) -> list[str]:
        names = [a.name or a.path for a in self.axis]
        if self.monte_carlo is not None:
            names += [p.name or p.path for p in self.monte_carlo.param]
        return names

    def paths(self) -> list[tuple[str, str]]:
        """`(name, path)` of every axis and Monte Carlo parameter."""
        pairs = [(a.name or a.path, a.path) for a in self.axis]
        if self.monte_carlo is not None:
            pairs += [(p.name or p.path, p.path) for p in self.monte_carlo.param]
        return pairs

    def axes(self) -> list[Axis]:
        """The axes: a zip group is one `Zip` where its first member stands, then the Monte
        Carlo draws. Raises `ValueError` for a zip group of unequal lengths."""
        axes: list = []
        groups: dict[str, list[Grid]] = {}
        for item in self.axis:
            if item.zip is None:
                axes.append(item.axis())
            else:
                if item.zip not in groups:
                    axes.append(item.zip)
                groups.setdefault(item.zip, []).append(item.axis())
        axes = [Zip(tuple(groups[a])) if isinstance(a, str) else a for a in axes]
        if self.monte_carlo is not None:
            mc = self.monte_carlo
            axes.append(MonteCarlo(mc.samples, tuple(p.axis() for p in mc.param), mc.seed))
        return axes
