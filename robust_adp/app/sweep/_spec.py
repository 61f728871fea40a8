"""Sweep specs: base configs plus `[[axis]]` and `[monte_carlo]` tables, read into axes."""

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import Field, Strict, ValidationError, model_validator

from ... import leaf_path
from ...sweep import Axis, Zip, variants
from .._axis_tables import AxesTables, StrictTable, one_line
from ..config import ConfigError, Study, apply_overrides, build_study, load_toml, read_raw


class SpecError(ValueError):
    """A bad sweep spec; `str(error)` is one line naming the key and what is wrong."""


class OutputSpec(StrictTable):
    """`trajectories`: keep the states every `decimate` output steps. `sensitivities`: the
    derivative of each metric with respect to each swept parameter, by forward-mode autodiff
    (set `controller.sign_width > 0`: the exact sgn has zero derivative)."""

    trajectories: bool = False
    decimate: Annotated[int, Strict(), Field(gt=0)] = 10
    sensitivities: bool = False


class SweepSpec(AxesTables):
    name: str
    description: str = ""
    base: str | dict[str, str]
    set: list[str] = []
    chunk_size: Annotated[int, Strict(), Field(gt=0)] = 256
    stepping: Literal["lockstep", "independent"] = "lockstep"
    output: OutputSpec = OutputSpec()

    @model_validator(mode="after")
    def _something_to_sweep(self):
        if not self.axis and self.monte_carlo is None:
            raise ValueError("a sweep needs at least one [[axis]] or a [monte_carlo] table")
        return self


def read_spec(path: str | Path, overrides: list[str] = ()) -> tuple[SweepSpec, dict[str, Study]]:
    """Read a spec and build its base config(s), by label, with `set` and `overrides` applied
    (float64 must be on: the loops' arrays are built here)."""
    path = Path(path)
    try:
        spec = SweepSpec.model_validate(load_toml(path, SpecError, "sweep spec"))
    except ValidationError as error:
        raise SpecError(one_line(error)) from None
    bases = spec.base if isinstance(spec.base, dict) else {"base": spec.base}
    studies = {}
    for label, file in bases.items():
        try:
            raw = apply_overrides(read_raw(path.parent / file), list(spec.set) + list(overrides))
            studies[label] = build_study(raw)
        except ConfigError as error:
            raise SpecError(f"base {label!r}: {error}") from None
    return spec, studies


def spec_axes(spec: SweepSpec) -> list[Axis]:
    """The spec's axes (`AxesTables.axes`), each zip named by its group (the dimension the
    group's axes share); `SpecError` where a zip group is uneven."""
    try:
        axes = spec.axes()
    except ValueError as error:
        raise SpecError(str(error)) from None
    # `axes` holds one Zip per group, in the order the groups first appear.
    groups = iter(dict.fromkeys(item.zip for item in spec.axis if item.zip is not None))
    return [dataclasses.replace(a, name=next(groups)) if isinstance(a, Zip) else a for a in axes]


def check_axes(spec: SweepSpec, studies: dict[str, Study]) -> None:
    """Each axis's path checked against every base's loop (`SpecError`, one line)."""
    pairs = spec.paths()
    for label, study in studies.items():
        where = base_suffix(label, studies)
        for name, path in pairs:
            head = path.split(".")[0]
            if head in ("sim", "metrics", "description"):
                raise SpecError(
                    f"axis {name}: {head} settings are not loop parameters and are the same for "
                    "every variant; run separate sweeps (with set) to vary them"
                )
            try:
                leaf_path(study.loop, path)
            except ValueError as error:
                message = f"{error}" if name == path else f"{name}: {error}"
                raise SpecError(f"axis {message}{where}") from None


def expand(spec: SweepSpec, studies: dict[str, Study]) -> dict[str, np.ndarray]:
    """Every base's table of variants (`_axes.variants`), each axis checked against its loop."""
    check_axes(spec, studies)
    axes = spec_axes(spec)
    tables = {}
    for label, study in studies.items():
        try:
            tables[label] = variants(study.loop, axes)[2]
        except ValueError as error:
            raise SpecError(f"axis {error}{base_suffix(label, studies)}") from None
    return tables


def base_suffix(label: str, studies: dict[str, Study]) -> str:
    """` (base 'label')` where the spec has several bases, else nothing."""
    return f" (base {label!r})" if len(studies) > 1 else ""


def fingerprint(spec: SweepSpec, studies: dict[str, Study]) -> str:
    """A hash of everything that determines the results (spec and resolved base configs)."""
    raws = {label: study.raw for label, study in studies.items()}
    payload = json.dumps({"spec": spec.model_dump(), "bases": raws}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()
