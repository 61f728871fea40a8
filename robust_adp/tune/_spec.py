"""Tuning specs: a base config, the config leaves to tune, an objective, an optimiser."""

from pathlib import Path
from typing import Annotated, Literal

import pydantic
from pydantic import BaseModel, ConfigDict, Field, model_validator

from ..config import ConfigError, apply_overrides, read_raw
from ..config._load import load_toml
from ..sweep._spec import AxisSpec, MonteCarloSpec, SpecError, _format
from ._objective import TERMS


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class ParamSpec(_Strict):
    """One tuned config leaf. `path` as in sweeps (a scalar into a vector leaf sets every
    element); `initial` defaults to the base config's value; `log = true` tunes log(value)
    (keeps it positive, relative steps); `lower`/`upper` is a box enforced every iteration."""

    path: str
    name: str | None = None
    initial: float | None = None
    lower: float | None = None
    upper: float | None = None
    log: bool = False

    @model_validator(mode="after")
    def _bounds(self):
        if self.lower is not None and self.upper is not None and self.lower > self.upper:
            raise ValueError("lower must not exceed upper")
        if self.log and self.lower is not None and self.lower < 0:
            raise ValueError("a log parameter needs lower >= 0")
        return self


class ObjectiveSpec(_Strict):
    """Weights of the metric terms (see `TERMS`); `normalise` divides each term by its value
    at the initial parameters, so the weights are relative and the initial loss is their sum;
    `aggregate` combines the scenarios (`mean`, or `max` for the worst case)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    rmse: Annotated[float, Field(ge=0)] = 0.0
    energy: Annotated[float, Field(ge=0)] = 0.0
    critic_weight_error: Annotated[float, Field(ge=0)] = 0.0
    actor_weight_error: Annotated[float, Field(ge=0)] = 0.0
    terminal_error: Annotated[float, Field(ge=0)] = 0.0
    observer_error: Annotated[float, Field(ge=0)] = 0.0
    normalise: bool = True
    aggregate: Literal["mean", "max"] = "mean"

    @model_validator(mode="after")
    def _some_term(self):
        if not any(getattr(self, k) > 0 for k in TERMS):
            raise ValueError(f"give a positive weight to at least one of {', '.join(TERMS)}")
        return self

    def weights(self) -> dict[str, float]:
        return {k: getattr(self, k) for k in TERMS if getattr(self, k) > 0}


class OptimizerSpec(_Strict):
    """An optax optimiser by name; every other key is passed to it (`learning_rate`, `b1`...)."""

    model_config = ConfigDict(extra="allow", allow_inf_nan=False)
    name: str = "adam"
    learning_rate: Annotated[float, Field(gt=0)] = 0.05

    def settings(self) -> dict:
        return {"learning_rate": self.learning_rate, **(self.model_extra or {})}


class ScenarioSpec(_Strict):
    """The robust option: the objective is aggregated over these variants of the base
    (initial conditions, disturbances, plant perturbations), axes and Monte Carlo as in
    sweeps; all scenarios are evaluated together with `vmap`."""

    axis: list[AxisSpec] = []
    monte_carlo: MonteCarloSpec | None = None


class TuneSpec(_Strict):
    name: str
    description: str = ""
    base: str
    set: list[str] = []
    param: list[ParamSpec] = Field(min_length=1)
    objective: ObjectiveSpec
    optimizer: OptimizerSpec = OptimizerSpec()
    iterations: Annotated[int, Field(ge=0)] = 30
    gradient: Literal["reverse", "forward"] = "reverse"
    checkpoints: Annotated[int, Field(gt=0)] | Literal["auto", "default"] = "auto"
    sign_width: Annotated[float, Field(ge=0)] = 0.05
    rtol: Annotated[float, Field(ge=0)] = 1e-4
    gtol: Annotated[float, Field(ge=0)] = 0.0
    patience: Annotated[int, Field(gt=0)] = 3
    max_halvings: Annotated[int, Field(ge=0)] = 8
    scenarios: ScenarioSpec | None = None
    measure_cost: bool = True

    @model_validator(mode="after")
    def _unique_names(self):
        names = [p.name or p.path for p in self.param]
        duplicate = {n for n in names if names.count(n) > 1}
        if duplicate:
            raise ValueError(f"param {sorted(duplicate)[0]!r} appears twice")
        return self


def read_tune_spec(path: str | Path, overrides: list[str] = ()) -> tuple[TuneSpec, dict]:
    """Read a tuning spec; returns it and the raw base config (its `set` and `overrides`
    applied)."""
    path = Path(path)
    raw = load_toml(path, SpecError, "tuning spec")
    try:
        spec = TuneSpec.model_validate(raw)
    except pydantic.ValidationError as error:
        raise SpecError(_format(error)) from None
    try:
        base = apply_overrides(read_raw(path.parent / spec.base), list(spec.set) + list(overrides))
    except ConfigError as error:
        raise SpecError(f"base: {error}") from None
    return spec, base
