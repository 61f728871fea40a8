"""Tuning specs: a base config, the loop leaves to tune, an objective, an optimiser."""

import math
from pathlib import Path
from typing import Annotated, Literal

import pydantic
from pydantic import ConfigDict, Field, model_validator

from ...sweep import Axis
from ...tune import TERMS, MetricObjective, TuneError, TuneParameter
from .._axis_tables import AxesTables, StrictTable, one_line
from ..config import ConfigError, Study, apply_overrides, build_study, load_toml, read_raw

# Numbers as TOML writes them: a quoted "40" or a boolean is refused, not converted.
_STRICT = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


class ParamSpec(StrictTable):
    """One tuned leaf: `path` names it on the loop (a scalar into a vector leaf sets every
    element); `initial` defaults to the base config's value; `log = true` tunes log(value)
    (keeps it positive, relative steps); `lower`/`upper` is a box enforced every iteration."""

    model_config = _STRICT

    path: str
    name: str | None = None
    initial: float | None = None
    lower: float | None = None
    upper: float | None = None
    log: bool = False

    @model_validator(mode="after")
    def _bounds(self):
        if self.lower is not None and self.upper is not None and self.lower >= self.upper:
            raise ValueError(
                f"lower must be below upper, got {self.lower} and {self.upper} (to hold a "
                "value fixed, set it in the base config)"
            )
        if self.log and self.lower is not None and self.lower < 0:
            raise ValueError("a log parameter needs lower >= 0")
        if self.log and self.upper is not None and self.upper <= 0:
            raise ValueError("a log parameter needs a positive upper bound")
        if self.initial is not None:
            # The same checks as `TuneParameter.check`, here where the spec is read; an
            # initial value taken from the base config is checked once the loop is built.
            try:
                self.parameter().check()
            except TuneError as error:
                raise ValueError(str(error).removeprefix(f"{self.name or self.path}: ")) from None
        return self

    def parameter(self) -> TuneParameter:
        lower = -math.inf if self.lower is None else self.lower
        upper = math.inf if self.upper is None else self.upper
        return TuneParameter(self.path, self.initial, lower, upper, self.log, self.name)


class ObjectiveSpec(StrictTable):
    """Weights of the metric terms (see `TERMS`); `normalise` divides each term by its value
    at the initial parameters, so the weights are relative and the initial loss is their sum;
    `aggregate` combines the scenarios (`mean`, or `max` for the worst case). `targets` (a
    table of values by term) makes the objective the weighted squared relative distance to
    them, `sum_k w_k ((term_k - target_k) / target_k)^2`, each targeted term weighted 1 unless
    its weight is given; every weighted term then needs a target, and `normalise` is off."""

    model_config = _STRICT

    rmse: Annotated[float, Field(ge=0)] = 0.0
    energy: Annotated[float, Field(ge=0)] = 0.0
    critic_weight_error: Annotated[float, Field(ge=0)] = 0.0
    actor_weight_error: Annotated[float, Field(ge=0)] = 0.0
    terminal_error: Annotated[float, Field(ge=0)] = 0.0
    observer_error: Annotated[float, Field(ge=0)] = 0.0
    normalise: bool = True
    aggregate: Literal["mean", "max"] = "mean"
    targets: dict[str, Annotated[float, pydantic.Strict()]] | None = None

    @model_validator(mode="after")
    def _some_term(self):
        if self.targets is not None:
            unknown = sorted(set(self.targets) - set(TERMS))
            if unknown:
                raise ValueError(f"targets.{unknown[0]}: unknown term (one of {', '.join(TERMS)})")
            if "normalise" in self.model_fields_set and self.normalise:
                raise ValueError(
                    "normalise: not with targets (each term is relative to its target)"
                )
            untargeted = [k for k in TERMS if getattr(self, k) > 0 and k not in self.targets]
            if untargeted:
                raise ValueError(f"{untargeted[0]}: a weighted term needs a target in targets")
            try:
                self.objective()
            except TuneError as error:
                raise ValueError(str(error).removeprefix("objective.")) from None
        elif not any(getattr(self, k) > 0 for k in TERMS):
            raise ValueError(f"give a positive weight to at least one of {', '.join(TERMS)}")
        return self

    def objective(self) -> MetricObjective:
        if self.targets is None:
            weights = {k: getattr(self, k) for k in TERMS}
            return MetricObjective(weights, normalise=self.normalise)
        weights = {k: getattr(self, k) or 1.0 for k in self.targets}
        return MetricObjective(weights, targets=dict(self.targets))


class OptimizerSpec(StrictTable):
    """An optax optimiser by name; every other key is passed to it (`learning_rate`, `b1`...)."""

    model_config = ConfigDict(extra="allow", allow_inf_nan=False, strict=True)
    name: str = "adam"
    learning_rate: Annotated[float, Field(gt=0)] = 0.05

    def settings(self) -> dict:
        return {"learning_rate": self.learning_rate, **(self.model_extra or {})}


class TuneSpec(StrictTable):
    model_config = _STRICT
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
    sign_width: Annotated[float, Field(ge=0)] | None = None
    rtol: Annotated[float, Field(ge=0)] = 1e-4
    gtol: Annotated[float, Field(ge=0)] = 0.0
    patience: Annotated[int, Field(gt=0)] = 3
    max_halvings: Annotated[int, Field(ge=0)] = 8
    scenarios: AxesTables | None = None  # the robust option: the objective over variants
    measure_cost: bool = False
    gradient_check: bool = True

    @model_validator(mode="after")
    def _unique_names(self):
        names = [p.name or p.path for p in self.param]
        duplicate = {n for n in names if names.count(n) > 1}
        if duplicate:
            raise ValueError(f"param {sorted(duplicate)[0]!r} appears twice")
        return self

    def parameters(self) -> list[TuneParameter]:
        return [p.parameter() for p in self.param]

    def seeds(self) -> dict[str, int]:
        """The seed of each random draw of the tuning, by its key in the spec: the Monte Carlo
        scenarios' `scenarios.monte_carlo.seed` (0 where not given), and an integer
        `optimizer.key` or `optimizer.seed` passed to the optimiser (`noisy_sgd`'s noise)."""
        seeds = {}
        if self.scenarios is not None and self.scenarios.monte_carlo is not None:
            seeds["scenarios.monte_carlo.seed"] = self.scenarios.monte_carlo.seed
        for key, value in (self.optimizer.model_extra or {}).items():
            if key in ("key", "seed") and isinstance(value, int) and not isinstance(value, bool):
                seeds[f"optimizer.{key}"] = value
        return seeds

    def scenario_axes(self) -> list[Axis] | None:
        try:
            return None if self.scenarios is None else self.scenarios.axes()
        except ValueError as error:
            raise TuneError(f"scenarios: {error}") from None


def read_tune_spec(path: str | Path, overrides: list[str] = ()) -> tuple[TuneSpec, Study]:
    """Read a tuning spec and build its base config: `sign_width` (as the override
    `controller.sign_width=...`, after the spec's `set`), then `overrides`. Raises
    `TuneError` with one line. JAX's float64 must be enabled first."""
    path = Path(path)
    raw = load_toml(path, TuneError, "tuning spec")
    try:
        spec = TuneSpec.model_validate(raw)
    except pydantic.ValidationError as error:
        raise TuneError(one_line(error)) from None
    sign = [] if spec.sign_width is None else [f"controller.sign_width={spec.sign_width!r}"]
    try:
        base = read_raw(path.parent / spec.base)
    except ConfigError as error:
        raise TuneError(f"base: {error}") from None
    try:
        return spec, build_study(apply_overrides(base, [*spec.set, *sign, *overrides]))
    except ConfigError as error:
        message = f"base: {error}"
    if sign:
        try:
            build_study(apply_overrides(base, [*spec.set, *overrides]))
        except ConfigError:
            pass
        else:
            message = "sign_width: needs a controller with a sign term (rise, tv_rise)"
    raise TuneError(message)
