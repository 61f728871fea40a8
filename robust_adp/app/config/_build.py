"""From TOML tables to Modules: `REGISTRIES[family][kind](**keys)`, recursively.

A table builds the Module its `kind` names in the registry of the family the field belongs to
(a plain string `"name"` is the table `{kind = "name"}`); every other key is a constructor
argument of that Module, under the name the constructor gives it. What a key may hold follows
from the constructor's annotation: an array field takes numbers or nested lists of numbers, a
`bool` field `true`/`false`, a `str` field a string, a Module field a table. The Modules check
their own values; this layer adds the key path to their messages.
"""

import collections.abc
import dataclasses
import inspect
import os
import types
import typing
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jaxtyping
import numpy as np

from ... import (
    ClosedLoop,
    controllers,
    disturbances,
    error_systems,
    learning,
    observers,
    plants,
    probing,
    references,
)
from ...engine import MetricSettings, SimulationSettings, time_grid
from ...metrics import window_mask
from ._load import ConfigError, apply_overrides, read_raw
from ._plugins import import_function, import_kind, is_import_path, load_plugins

REGISTRIES: dict[type, dict[str, type]] = {
    plants.AbstractPlant: plants.PLANTS,
    references.AbstractReference: references.REFERENCES,
    disturbances.AbstractDisturbance: disturbances.DISTURBANCES,
    error_systems.AbstractErrorSystem: error_systems.ERROR_SYSTEMS,
    controllers.AbstractRobustController: controllers.CONTROLLERS,
    learning.AbstractLearner: learning.LEARNERS,
    learning.AbstractBasis: learning.BASES,
    learning.AbstractCovariancePolicy: learning.COVARIANCE_POLICIES,
    observers.AbstractObserver: observers.OBSERVERS,
    observers.AbstractObserverGain: observers.OBSERVER_GAINS,
    probing.AbstractProbingSignal: probing.PROBING,
}

_KIND = "kind"


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _options(annotation) -> tuple:
    """The members of a union annotation (`X | None` is `(X, None)`), else `(annotation,)`."""
    if isinstance(annotation, types.UnionType) or typing.get_origin(annotation) is typing.Union:
        return typing.get_args(annotation)
    return (annotation,)


def _family(annotation) -> type | None:
    """The abstract base (a key of `REGISTRIES`) a field's annotation belongs to."""
    for option in _options(annotation):
        if isinstance(option, type):
            for base in REGISTRIES:
                if issubclass(option, base):
                    return base
    return None


def registry_of(annotation) -> dict[str, type] | None:
    base = _family(annotation)
    return None if base is None else REGISTRIES[base]


def _is_array(annotation) -> bool:
    return any(
        isinstance(o, type) and issubclass(o, jaxtyping.AbstractArray) for o in _options(annotation)
    )


def _numbers(path: str, value) -> np.ndarray:
    """A number or a rectangular nested list of numbers, as a float64 array."""

    def check(item):
        if isinstance(item, list):
            for entry in item:
                check(entry)
        elif isinstance(item, bool) or not isinstance(item, int | float):
            raise ConfigError(f"{path}: must be a number or an array of numbers, got {item!r}")

    check(value)
    try:
        return np.asarray(value, dtype=np.float64)
    except ValueError:
        raise ConfigError(f"{path}: must be a rectangular array of numbers") from None


def _plain(path: str, annotation, value):
    """A `bool`, `int`, `float`, `str` or sequence value, checked strictly against its type."""
    options = [o for o in _options(annotation) if o is not type(None)]
    for option in options:
        origin = typing.get_origin(option)
        if origin in (tuple, list):
            (item,) = typing.get_args(option)[:1]
            if isinstance(value, list):
                return tuple(_plain(f"{path}.{i}", item, v) for i, v in enumerate(value))
        elif option is bool and isinstance(value, bool):
            return value
        elif option is int and isinstance(value, int) and not isinstance(value, bool):
            return value
        elif option is float and isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
        elif option is str and isinstance(value, str):
            return value
    names = " or ".join(_describe(o) for o in options)
    raise ConfigError(f"{path}: must be {names}, got {value!r}")


def _describe(annotation) -> str:
    origin = typing.get_origin(annotation)
    if origin in (tuple, list):
        item = typing.get_args(annotation)[0]
        plural = {bool: "booleans", int: "integers", float: "numbers", str: "strings"}
        return f"a list of {plural.get(item, _describe(item))}"
    return {bool: "true or false", int: "an integer", float: "a number", str: "a string"}.get(
        annotation, getattr(annotation, "__name__", str(annotation))
    )


def constructor_parameters(cls: type) -> dict[str, inspect.Parameter]:
    """The constructor's keyword parameters, annotated with the field's declared type (a
    field with a converter is `Any` in the generated `__init__`)."""
    fields = {f.name: f.type for f in dataclasses.fields(cls)}
    return {
        name: p.replace(annotation=fields.get(name, p.annotation))
        for name, p in inspect.signature(cls).parameters.items()
        if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)
    }


def build_module(cls: type, table: dict, path: str = ""):
    """`cls(**keys)` from a TOML table (without `kind`), every value checked and converted."""
    parameters = constructor_parameters(cls)
    for key in table:
        if key not in parameters:
            raise ConfigError(
                f"{_join(path, key)}: unknown key ({cls.__name__} takes "
                f"{', '.join(parameters) or 'no keys'})"
            )
    kwargs = {}
    for name, parameter in parameters.items():
        key_path = _join(path, name)
        if name not in table:
            if parameter.default is inspect.Parameter.empty:
                raise ConfigError(f"{key_path}: missing required key")
            continue
        kwargs[name] = _value(key_path, parameter.annotation, table[name], kwargs)
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as error:
        message = str(error).strip().splitlines()[0] if str(error).strip() else repr(error)
        names_a_key = message.split(":")[0].split(".")[0] in parameters
        if path and not names_a_key:
            message = f": {message}"
        elif path:
            message = f".{message}"
        raise ConfigError(f"{path}{message}") from None


def _value(path: str, annotation, value, built: dict):
    registry = registry_of(annotation)
    if registry is not None:
        return build_component(registry, value, path)
    if annotation is jaxtyping.PyTree:
        return _state(path, value, built)
    if _is_array(annotation):
        return _numbers(path, value)
    if typing.get_origin(annotation) is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: must be a table of named numbers or arrays")
        return {key: _numbers(_join(path, key), item) for key, item in value.items()}
    if _is_function(annotation):
        if not (isinstance(value, str) and is_import_path(value)):
            raise ConfigError(f"{path}: must name a function as 'module:function', got {value!r}")
        return import_function(path, value)
    return _plain(path, annotation, value)


def _is_function(annotation) -> bool:
    return any(
        o is collections.abc.Callable or typing.get_origin(o) is collections.abc.Callable
        for o in _options(annotation)
    )


def _state(path: str, value, built: dict):
    """The plant's initial state from its table (`[initial]`: the fields of its state type)."""
    plant = built.get("plant")
    state_type = None if plant is None else type(plant).state_type
    if state_type is None:
        if not isinstance(value, list):
            raise ConfigError(f"{path}: must be an array of numbers (the plant's state)")
        return _finite(path, _numbers(path, value))
    if not isinstance(value, dict):
        raise ConfigError(f"{path}: must be a table of {state_type.__name__}'s fields")
    names = [f.name for f in dataclasses.fields(state_type)]
    for key in value:
        if key not in names:
            raise ConfigError(
                f"{_join(path, key)}: unknown key ({state_type.__name__} has {', '.join(names)})"
            )
    missing = [n for n in names if n not in value]
    if missing:
        raise ConfigError(f"{_join(path, missing[0])}: missing required key")
    return state_type(
        **{n: _finite(_join(path, n), _numbers(_join(path, n), value[n])) for n in names}
    )


def _finite(path: str, array: np.ndarray) -> np.ndarray:
    if not np.all(np.isfinite(array)):
        raise ConfigError(f"{path}: must be finite, got {array.tolist()}")
    return array


def describe_key(annotation) -> str:
    """What a config key of this constructor annotation takes, in words."""
    if registry_of(annotation) is not None:
        return "a table (kind = ...)"
    if annotation is jaxtyping.PyTree:
        return "a table of the plant's state"
    if _is_array(annotation):
        return "a number or an array"
    if typing.get_origin(annotation) is dict:
        return "a table of named numbers or arrays"
    if _is_function(annotation):
        return "a function, 'module:function'"
    return " or ".join(_describe(o) for o in _options(annotation) if o is not type(None))


def _keys(cls: type) -> dict[str, str]:
    keys = {}
    factories = {
        f.name: f.default_factory
        for f in dataclasses.fields(cls)
        if f.default_factory is not dataclasses.MISSING
    }
    for name, parameter in constructor_parameters(cls).items():
        text = describe_key(parameter.annotation)
        if parameter.default is not inspect.Parameter.empty:
            default = factories[name]() if name in factories else parameter.default
            shown = np.asarray(default).tolist() if eqx.is_array(default) else default
            text += f" (default {shown!r})"
        keys[name] = text
    return keys


def kind_classes() -> dict[str, dict[str, type]]:
    """The classes a config can name at each table: table path (`controller`,
    `learner.basis`, ...) -> kind -> class; the settings tables `sim` and `metrics` have one
    entry, under the kind `""`."""
    out: dict[str, dict[str, type]] = {}

    def visit(path: str, registry: dict[str, type]) -> None:
        if path in out:
            return
        out[path] = dict(registry)
        for cls in registry.values():
            for name, parameter in constructor_parameters(cls).items():
                inner = registry_of(parameter.annotation)
                if inner is not None:
                    visit(f"{path}.{name}", inner)

    for name, parameter in constructor_parameters(ClosedLoop).items():
        registry = registry_of(parameter.annotation)
        if registry is not None:
            visit(name, registry)
    # The settings tables have no kind: their keys under the empty kind.
    out["sim"] = {"": SimulationSettings}
    out["metrics"] = {"": MetricSettings}
    return out


def kinds() -> dict[str, dict[str, dict[str, str]]]:
    """The kinds a config can name at each table, with their keys, read from the constructors:
    table path (`controller`, `learner.basis`, ...) -> kind -> key -> what it takes; the
    settings tables `sim` and `metrics` have one entry, under the kind `""`."""
    return {
        table: {kind: _keys(cls) for kind, cls in entries.items()}
        for table, entries in kind_classes().items()
    }


def build_component(registry: dict[str, type], value, path: str):
    """The Module a table (or a bare kind name) describes: `kind` is a key of `registry`, or
    the import path `"module:Class"` of a subclass of the registry's family."""
    if isinstance(value, str):
        value = {_KIND: value}
    known = ", ".join(registry)
    if not isinstance(value, dict):
        raise ConfigError(f"{path}: must be a table with a kind (one of {known})")
    if _KIND not in value:
        raise ConfigError(f"{path}.kind: missing (one of {known})")
    kind = value[_KIND]
    if not isinstance(kind, str):
        raise ConfigError(f"{path}.kind: must be a string (one of {known}), got {kind!r}")
    if is_import_path(kind):
        base = next(b for b, r in REGISTRIES.items() if r is registry)
        cls = import_kind(path, kind, base)
    elif kind in registry:
        cls = registry[kind]
    else:
        raise ConfigError(f"{path}.kind: unknown kind {kind!r} (one of {known}, or 'module:Class')")
    keys = {k: v for k, v in value.items() if k != _KIND}
    return build_module(cls, keys, path)


@dataclasses.dataclass(frozen=True)
class Study:
    """A config file built: the loop, how to simulate and measure it, and the resolved TOML."""

    loop: ClosedLoop
    sim: SimulationSettings
    metrics: MetricSettings
    description: str
    raw: dict[str, Any]


STUDY_KEYS = ("description", "plugins", "sim", "metrics")


def build_study(raw: dict) -> Study:
    """The loop, simulation and metric settings of a resolved config (after `extends`)."""
    description = raw.get("description", "")
    if not isinstance(description, str):
        raise ConfigError("description: must be a string")
    for key in ("sim", "metrics"):
        if not isinstance(raw.get(key, {}), dict):
            raise ConfigError(f"{key}: must be a table")
    load_plugins(raw.get("plugins", []))
    loop_table = {k: v for k, v in raw.items() if k not in STUDY_KEYS}
    loop = build_module(ClosedLoop, loop_table)
    if "sim" not in raw:
        raise ConfigError("sim: missing required table")
    sim = build_module(SimulationSettings, raw["sim"], "sim")
    metrics = build_module(MetricSettings, raw.get("metrics", {}), "metrics")
    _check_metrics(metrics, loop, sim)
    _check_fits_in_memory(loop, sim)
    return Study(loop=loop, sim=sim, metrics=metrics, description=description, raw=raw)


def _physical_memory() -> int | None:
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, ValueError, OSError):
        return None


def _check_fits_in_memory(loop: ClosedLoop, sim: SimulationSettings) -> None:
    """Refuse a run whose sample and state grids cannot be held: it keeps one sample (the
    metrics' signals) every `sample_dt` and one closed-loop state every `output_dt`, and
    holds them twice while solving (the solver's buffers and the result)."""
    memory = _physical_memory()
    if memory is None:
        return
    length = sim.t1 - sim.t0
    samples = round(length / sim.sample_dt) + 1
    states = round(length / sim.output_dt) + 1

    def size(tree) -> int:
        return sum(leaf.size * leaf.dtype.itemsize for leaf in jax.tree.leaves(tree))

    one_sample = jax.eval_shape(lambda: loop.samples(sim.t0, loop.init()))
    one_state = eqx.filter_eval_shape(loop.init)
    need = samples * (size(one_sample) + 8) + states * (size(one_state) + 8)
    if 2 * need > memory:
        raise ConfigError(
            f"sim.t1: a run of t1 - t0 = {length:g} s keeps {samples:.3g} samples (every "
            f"sample_dt = {sim.sample_dt:g} s) and {states:.3g} states (every output_dt = "
            f"{sim.output_dt:g} s), {need / 2**30:.3g} GiB held twice while solving, more "
            f"than this machine's {memory / 2**30:.3g} GiB; shorten the run or raise "
            "sim.sample_dt and sim.output_dt"
        )


def _check_metrics(metrics: MetricSettings, loop: ClosedLoop, sim: SimulationSettings) -> None:
    if metrics.rmse_window is not None:
        start, stop = metrics.rmse_window
        slack = 1e-9 * max(1.0, abs(sim.t0), abs(sim.t1))
        if start < sim.t0 - slack or stop > sim.t1 + slack:
            raise ConfigError(
                f"metrics.rmse_window: [{start:g}, {stop:g}] must lie within the run, "
                f"[sim.t0, sim.t1] = [{sim.t0:g}, {sim.t1:g}]"
            )
        ts = time_grid(sim.t0, sim.t1, sim.sample_dt)
        if not np.any(window_mask(ts, metrics.rmse_window)):
            raise ConfigError(
                f"metrics.rmse_window: [{start:g}, {stop:g}] holds no metric sample (every "
                f"sim.sample_dt = {sim.sample_dt:g} s from {sim.t0:g})"
            )
    samples = jax.eval_shape(lambda: loop.samples(0.0, loop.init()))
    size = samples.tracking_error.shape[0]
    if metrics.error_components and max(metrics.error_components) >= size:
        raise ConfigError(
            f"metrics.error_components: the tracking error has {size} components "
            f"(0 to {size - 1}), got {list(metrics.error_components)}"
        )
    if metrics.ideal_weights is not None:
        learner_state = eqx.filter_eval_shape(loop.learner.init)
        # A loop without a learner state has no weight error to measure (as in `metrics`).
        weights = None if learner_state is None else learner_state.critic_weights
        if weights is not None and np.shape(metrics.ideal_weights) != weights.shape:
            raise ConfigError(
                f"metrics.ideal_weights: must have shape {weights.shape} like the critic's "
                f"weights, got {np.shape(metrics.ideal_weights)}"
            )


def load_config(path: str | Path, overrides: list[str] = ()) -> Study:
    """Read `path` (with `extends`), apply `--set` overrides and build it into a `Study`.

    Raises `ConfigError` with one line naming the key and what is wrong.
    """
    return build_study(apply_overrides(read_raw(path), list(overrides)))
