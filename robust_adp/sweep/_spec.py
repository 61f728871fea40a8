"""Sweep specs: a base config plus axes over numeric config leaves, expanded into variants."""

import copy
import hashlib
import itertools
import json
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from ..config import ConfigError, apply_overrides, read_raw
from ..config._load import load_toml


class SpecError(ValueError):
    """A bad sweep spec; `str(error)` is one line naming the key and what is wrong."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class AxisSpec(_Strict):
    """One grid axis: exactly one of `values`, `linspace = [start, stop, num]`,
    `logspace = [start, stop, num]` (decades, like numpy). Axes sharing a `zip` group vary
    together (equal lengths); the groups and the other axes form a product."""

    path: str
    values: list[float] | None = None
    linspace: tuple[float, float, int] | None = None
    logspace: tuple[float, float, int] | None = None
    zip: str | None = None
    name: str | None = None

    @model_validator(mode="after")
    def _one_source(self):
        given = [k for k in ("values", "linspace", "logspace") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError("give exactly one of values, linspace, logspace")
        for key in ("linspace", "logspace"):
            spec = getattr(self, key)
            if spec is not None and spec[2] < 1:
                raise ValueError(f"{key} needs a positive count, got {spec[2]}")
        if self.values is not None and len(self.values) == 0:
            raise ValueError("values is empty")
        return self

    def grid(self) -> np.ndarray:
        if self.values is not None:
            return np.asarray(self.values, dtype=float)
        if self.linspace is not None:
            return np.linspace(*self.linspace[:2], self.linspace[2])
        return np.logspace(*self.logspace[:2], self.logspace[2])


class RandomParamSpec(_Strict):
    """A Monte Carlo parameter: exactly one of `uniform = [low, high]`,
    `normal = [mean, std]`, `percent = p` (uniform within +/- p % of the base value)."""

    path: str
    uniform: tuple[float, float] | None = None
    normal: tuple[float, float] | None = None
    percent: Annotated[float, Field(gt=0)] | None = None
    name: str | None = None

    @model_validator(mode="after")
    def _one_distribution(self):
        given = [k for k in ("uniform", "normal", "percent") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError("give exactly one of uniform, normal, percent")
        if self.normal is not None and self.normal[1] < 0:
            raise ValueError("normal std must be non-negative")
        if self.uniform is not None and self.uniform[1] < self.uniform[0]:
            raise ValueError("uniform needs low <= high")
        return self


class MonteCarloSpec(_Strict):
    samples: Annotated[int, Field(gt=0)]
    seed: int = 0
    param: list[RandomParamSpec] = Field(min_length=1)


class OutputSpec(_Strict):
    """`trajectories`: keep the states every `decimate` output steps. `sensitivities`: the
    derivative of each metric with respect to each swept parameter, by forward-mode autodiff
    (set `controller.sign_width > 0`: the exact sgn has zero derivative)."""

    trajectories: bool = False
    decimate: Annotated[int, Field(gt=0)] = 10
    sensitivities: bool = False


class SweepSpec(_Strict):
    name: str
    description: str = ""
    base: str | dict[str, str]
    set: list[str] = []
    chunk_size: Annotated[int, Field(gt=0)] = 256
    stepping: Literal["lockstep", "independent"] = "lockstep"
    axis: list[AxisSpec] = []
    monte_carlo: MonteCarloSpec | None = None
    output: OutputSpec = OutputSpec()

    @model_validator(mode="after")
    def _something_to_sweep(self):
        if not self.axis and self.monte_carlo is None:
            raise ValueError("a sweep needs at least one [[axis]] or a [monte_carlo] table")
        names = [a.name or a.path for a in self.axis]
        if self.monte_carlo is not None:
            names += [p.name or p.path for p in self.monte_carlo.param]
        duplicate = {n for n in names if names.count(n) > 1}
        if duplicate:
            raise ValueError(f"axis {sorted(duplicate)[0]!r} appears twice")
        return self


def _format(error) -> str:
    first = error.errors()[0]
    where = ".".join(str(p) for p in first["loc"])
    message = first["msg"].removeprefix("Value error, ")
    if first["type"] == "extra_forbidden":
        message = "unknown key"
    elif first["type"] == "missing":
        message = "missing required key"
    return f"{where}: {message}" if where else message


def read_spec(path: str | Path, overrides: list[str] = ()) -> tuple[SweepSpec, dict]:
    """Read a spec; returns it and the raw base config(s) by label (`--set` applied)."""
    import pydantic

    path = Path(path)
    raw = load_toml(path, SpecError, "sweep spec")
    try:
        spec = SweepSpec.model_validate(raw)
    except pydantic.ValidationError as error:
        raise SpecError(_format(error)) from None
    bases = spec.base if isinstance(spec.base, dict) else {"base": spec.base}
    raws = {}
    for label, file in bases.items():
        try:
            raws[label] = apply_overrides(
                read_raw(path.parent / file), list(spec.set) + list(overrides)
            )
        except ConfigError as error:
            raise SpecError(f"base {label!r}: {error}") from None
    return spec, raws


def _get(raw: dict, path: str):
    node = raw
    for part in path.split("."):
        if isinstance(node, dict) and part in node:
            node = node[part]
        elif isinstance(node, list) and part.isdigit() and int(part) < len(node):
            node = node[int(part)]
        else:
            raise SpecError(f"axis {path!r}: no such numeric config key in the base config")
    return node


def _check_numeric(path: str, value) -> None:
    flat = np.asarray(value, dtype=object).ravel()
    if isinstance(value, bool) or not all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in flat
    ):
        raise SpecError(f"axis {path!r}: {value!r} is not a numeric config leaf")


def set_value(raw: dict, path: str, value: float) -> dict:
    """Set a numeric leaf; a scalar into a list leaf sets every element (`controller.ks0`)."""
    raw = copy.deepcopy(raw)
    parts = path.split(".")
    node = raw
    for part in parts[:-1]:
        node = node[int(part)] if isinstance(node, list) else node[part]
    key = int(parts[-1]) if isinstance(node, list) else parts[-1]
    current = node[key]
    if isinstance(current, list):
        if any(isinstance(v, list) for v in current):
            raise SpecError(f"axis {path!r}: a matrix; sweep one element (e.g. {path}.0.0)")
        node[key] = [float(value)] * len(current)
    else:
        node[key] = float(value)
    return raw


class Variant:
    """One variant: its base label, the raw config and the swept values by axis name."""

    def __init__(self, base: str, raw: dict, values: dict[str, float]):
        self.base, self.raw, self.values = base, raw, values


def axis_names(spec: SweepSpec) -> list[str]:
    names = [a.name or a.path for a in spec.axis]
    if spec.monte_carlo is not None:
        names += [p.name or p.path for p in spec.monte_carlo.param]
    return names


def _axis_paths(spec: SweepSpec) -> list[str]:
    """Config paths of the axes, in the order of `axis_names`."""
    return list(_paths(spec).values())


def _paths(spec: SweepSpec) -> dict[str, str]:
    out = {a.name or a.path: a.path for a in spec.axis}
    if spec.monte_carlo is not None:
        out.update({p.name or p.path: p.path for p in spec.monte_carlo.param})
    return out


def expand(spec: SweepSpec, raws: dict[str, dict]) -> list[Variant]:
    """All variants, in a fixed order: bases, then the product of the grid factors (zip groups
    as one factor, in order of first appearance), then the Monte Carlo samples."""
    first_raw = next(iter(raws.values()))
    for name, path in _paths(spec).items():
        if path.split(".")[0] in ("sim", "metrics", "study", "description"):
            raise SpecError(
                f"axis {name!r}: {path.split('.')[0]} settings are the same for every "
                "variant; run separate sweeps to vary them"
            )
        for raw in raws.values():
            _check_numeric(name, _get(raw, path))
    factors: list[list[dict[str, float]]] = []
    groups: dict[str, list[AxisSpec]] = {}
    order: list[str | AxisSpec] = []
    for axis in spec.axis:
        if axis.zip is None:
            order.append(axis)
        else:
            if axis.zip not in groups:
                order.append(axis.zip)
            groups.setdefault(axis.zip, []).append(axis)
    for item in order:
        members = [item] if isinstance(item, AxisSpec) else groups[item]
        grids = [m.grid() for m in members]
        if len({len(g) for g in grids}) != 1:
            raise SpecError(
                f"zip group {item!r}: axes have different lengths {[len(g) for g in grids]}"
            )
        factors.append(
            [
                {m.name or m.path: float(g[i]) for m, g in zip(members, grids, strict=True)}
                for i in range(len(grids[0]))
            ]
        )
    samples = [{}]
    if spec.monte_carlo is not None:
        samples = _monte_carlo(spec.monte_carlo, first_raw)
    paths = _paths(spec)
    variants = []
    for label, raw in raws.items():
        for combo in itertools.product(*factors):
            for sample in samples:
                values = {}
                for part in combo:
                    values.update(part)
                values.update(sample)
                variant_raw = raw
                for name, value in values.items():
                    variant_raw = set_value(variant_raw, paths[name], value)
                variants.append(Variant(label, variant_raw, values))
    return variants


def _monte_carlo(mc: MonteCarloSpec, raw: dict) -> list[dict[str, float]]:
    rng = np.random.default_rng(mc.seed)
    columns = {}
    for param in mc.param:
        name = param.name or param.path
        if param.uniform is not None:
            columns[name] = rng.uniform(*param.uniform, size=mc.samples)
        elif param.normal is not None:
            columns[name] = rng.normal(*param.normal, size=mc.samples)
        else:
            base = np.asarray(_get(raw, param.path), dtype=float)
            if base.ndim != 0:
                raise SpecError(f"axis {name!r}: percent needs a scalar leaf (e.g. {param.path}.0)")
            scale = rng.uniform(-1, 1, size=mc.samples) * param.percent / 100
            columns[name] = float(base) * (1 + scale)
    return [{k: float(v[i]) for k, v in columns.items()} for i in range(mc.samples)]


def fingerprint(spec: SweepSpec, raws: dict[str, dict]) -> str:
    """A hash of everything that determines the results (spec and resolved base configs)."""
    payload = json.dumps({"spec": spec.model_dump(), "bases": raws}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()
