"""One study run: simulate a config, compute its metrics, write the run directory."""

from __future__ import annotations

import dataclasses
import inspect
import json
import time
from pathlib import Path
from typing import TYPE_CHECKING

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import tomli_w

from .. import ClosedLoop, Signals, metrics, phases
from ..engine import STATUS, Trajectory, simulate, status_code
from ._atomic import atomic_directory, foreign_entry, write_netcdf
from ._export_cache import prepare
from ._lqr_record import lqr_record
from ._metric_units import metric_units
from ._provenance import provenance, provenance_attrs
from .config import MetricSettings, SimulationSettings, Study
from .config._build import REGISTRIES, STUDY_KEYS, constructor_parameters, registry_of
from .config._plugins import import_kind, is_import_path
from .observables import (
    CONVENTIONS,
    WEIGHT,
    Dimension,
    Observable,
    Observables,
    concatenated,
    controller_observables,
    error_system_observables,
    learner_observables,
    observer_observables,
    plant_observables,
    reference_observables,
)

if TYPE_CHECKING:
    import xarray as xr


class RunResult(eqx.Module):
    """A finished run: its config, loop, trajectory, the signals on the output grid, metrics
    and timings."""

    config: Study = eqx.field(static=True)
    loop: ClosedLoop
    trajectory: Trajectory
    signals: Signals
    metrics: dict = eqx.field(static=True)


def _simulate_and_measure(loop, sim, progress, metric_args):
    """The solve, the signals on the output grid and the scalar metrics, in one compiled
    function: traced and compiled once (evaluated op by op after the solve, the metrics took
    seconds). Nothing is reverse-differentiated: the solve runs diffrax's plain loops, which
    trace and compile faster than the checkpointed ones reverse mode needs."""
    trajectory = simulate(
        loop, sim.t1, progress=progress, adjoint=dfx.ForwardMode(), **sim.simulate_options()
    )
    signals = jax.vmap(loop.signals)(trajectory.ts, trajectory.states)
    components, ideal, settle_fraction, reduction, window = metric_args
    scalars = metrics.trajectory_metrics(
        trajectory,
        components=components,
        ideal=ideal,
        settle_fraction=settle_fraction,
        rmse_reduction=reduction,
        rmse_window=window,
    )
    return trajectory, signals, scalars, status_code(trajectory)


def _metric_args(config: Study):
    ideal = config.metrics.ideal_weights
    components = config.metrics.error_components
    return (
        None if components is None else np.asarray(components),
        None if ideal is None else jnp.asarray(ideal),
        config.metrics.settle_fraction,
        config.metrics.rmse_reduction,
        config.metrics.rmse_window,
    )


def weight_labels(loop, size: int) -> list[str]:
    """The label of each of the learner's `size` weights, as its dimension in
    `trajectory.nc` holds them: the basis term each multiplies (`term_labels`), else
    `W1, ..., WN`."""
    observable = observables(loop).get("state.learner.critic_weights")
    if observable is None or observable.dimension is None:
        return list(WEIGHT.coordinate_labels(size))
    return list(observable.dimension.coordinate_labels(size))


def compute_metrics(config: Study, trajectory: Trajectory, scalars, status) -> dict:
    """The metrics of `metrics.json` (plain Python values), from the trajectory, its
    `metrics.trajectory_metrics` and its `status_code`, with the `units` of each scalar
    metric (`_metric_units.metric_units`)."""
    scalars = jax.tree.map(np.asarray, scalars)
    ideal = config.metrics.ideal_weights
    components = config.metrics.error_components
    window = config.metrics.rmse_window
    out = {
        "rmse": float(scalars["rmse"]),
        "rmse_error_components": None if components is None else list(components),
        "rmse_reduction": config.metrics.rmse_reduction,
        "rmse_window": None if window is None else list(window),
        "energy": float(scalars["energy"]),
        "t_final": float(config.sim.t1),
        "solver": config.sim.describe(),
        "num_steps": int(trajectory.num_steps),
        "num_rejected_steps": int(trajectory.num_rejected_steps),
        "num_events": int(trajectory.num_events),
        "status": STATUS[int(status)],
        "sample_dt": config.sim.sample_dt,
        "num_samples": int(trajectory.sample_ts.shape[0]),
    }
    if "final_critic_weights" in scalars:
        out["weight_labels"] = weight_labels(config.loop, len(scalars["final_critic_weights"]))
        out["final_critic_weights"] = scalars["final_critic_weights"].tolist()
        out["final_actor_weights"] = scalars["final_actor_weights"].tolist()
        if ideal is not None:
            out["ideal_weights"] = np.asarray(ideal).tolist()
            out["critic_weight_error"] = float(scalars["critic_weight_error"])
            out["actor_weight_error"] = float(scalars["actor_weight_error"])
    if "observer_convergence_time" in scalars:
        out["observer_convergence_time"] = float(scalars["observer_convergence_time"])
        out["observer_settle_fraction"] = config.metrics.settle_fraction
    events = np.asarray(trajectory.event_times)
    out["event_times"] = events[np.isfinite(events)].tolist()
    out["units"] = metric_units(config.loop, config.metrics, trajectory, list(out))
    return out


def run_config(
    config: Study, *, progress: bool = False, export_cache: Path | None = None
) -> RunResult:
    """Simulate a validated config (compiled) and compute its metrics, with timings.

    `export_cache`: a directory keeping the traced and lowered solve and metrics across
    processes (`_export_cache.prepare`), so that a later run of the same config structure
    skips tracing too (None: traced in every process; a run with `progress` is never kept,
    its host callback cannot be exported)."""
    loop = config.loop
    args = (loop, config.sim, progress, _metric_args(config))
    start = time.perf_counter()
    directory = None if progress else export_cache
    solve = prepare(_simulate_and_measure, *args, directory=directory, eager=True, what="the solve")
    prepared = time.perf_counter()
    started_at = time.time()
    phases.enter("simulating", f"{config.sim.t1 - config.sim.t0:g} s")
    trajectory, signals, scalars, status = jax.block_until_ready(solve(*args))
    wall = time.perf_counter() - start
    result = compute_metrics(config, trajectory, scalars, status)
    lqr = lqr_record(loop, directory=export_cache)  # an LQR baseline's K, eigenvalues, (A, B)
    if lqr is not None:
        result["lqr"] = lqr
    result["wall_time_s"] = wall
    # Loading or tracing, lowering and compiling happen in `prepare`, before the solve.
    result["compile_time_s"] = prepared - start
    result["simulate_time_s"] = wall - result["compile_time_s"]
    result["simulation_started_unix"] = started_at
    result["executable_cache"] = {"solve": solve.status}
    recorded = phases.active()
    if recorded is not None:  # from the command line: the process's phases so far
        result["process_phases_s"] = recorded.totals()
    result["provenance"] = provenance(seeds={})  # a run draws nothing at random
    return RunResult(
        config=config, loop=loop, trajectory=trajectory, signals=signals, metrics=result
    )


def named_leaves(tree, prefix: str):
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        name = jax.tree_util.keystr(path, simple=True, separator=".")
        yield f"{prefix}.{name}", leaf


# The component that declares each signal of `Signals`, and its key.
_SIGNAL_OWNERS = {
    "tracking_error": ("error_system", "tracking_error"),
    "plant_input": ("plant", "input"),
    "robust_term": ("controller", "term"),
    "lumped_uncertainty": ("error_system", "lumped_uncertainty"),
    "disturbance_estimate": ("observer", "estimate"),
    "disturbance": ("plant", "disturbance"),
    "bellman_error": ("learner", "bellman_error"),
}


def observables(loop) -> dict[str, Observable]:
    """What each variable of the loop's trajectory dataset is, as its components declare it
    (`Observable`; empty for a loop that is not a `ClosedLoop`). Each component is asked in
    turn, given what the components before it declared: the plant; the reference, given the
    plant coordinate the error system `tracks`; the error system; the controller, the
    learner and the observer."""
    if not isinstance(loop, ClosedLoop):
        return {}
    plant = Observables(plant_observables(loop.plant))
    tracks = loop.error_system.tracks
    reference = Observables(
        reference_observables(loop.reference, None if tracks is None else plant[f"state.{tracks}"])
    )
    errors = Observables(error_system_observables(loop.error_system, plant, reference))
    signals = eqx.filter_eval_shape(
        lambda: loop.error_system(loop.model, loop.initial, loop.reference, loop.reference.init())
    )
    blocks = [(errors[f"state.{name}"], stop - start) for name, start, stop in signals.state_blocks]
    if blocks:
        state = concatenated("learner state X", blocks)
        dimension = Dimension("learner_state", "component of the learner state X", state.labels)
        state = state._replace(dimension=dimension)
    else:
        state = errors["state"]
    declared = {
        "plant": plant,
        "reference": reference,
        "error_system": errors,
        "controller": Observables(controller_observables(loop.controller, plant, errors)),
        "learner": Observables(
            learner_observables(loop.learner, state.channel_labels(signals.state.shape[0]))
        ),
        "observer": Observables(observer_observables(loop.observer, plant)),
    }
    out = {}
    for name, _ in named_leaves(eqx.filter_eval_shape(loop.init), "state"):
        component, _, field = name.removeprefix("state.").partition(".")
        out[name] = declared[component]["state" + (f".{field}" if field else "")]
    for name, (component, key) in _SIGNAL_OWNERS.items():
        out[f"signals.{name}"] = declared[component][key]
    inputs = plant["input"]
    out["signals.control"] = Observable(
        "learner's control u", inputs.units, "u", dimension=inputs.dimension
    )
    out["signals.state"] = state
    if tracks is not None:
        out["signals.reference_position"] = reference["position"]
    out["sample.tracking_error"] = out["signals.tracking_error"]
    out["sample.plant_input"] = out["signals.plant_input"]
    return out


def _plain_default(value):
    """A constructor's default as a JSON value: a Module as its table (its `kind` and its
    fields), an array as nested lists, a function as its import path `module:name`."""
    if isinstance(value, eqx.Module):
        cls = type(value)
        kinds = {c: kind for registry in REGISTRIES.values() for kind, c in registry.items()}
        kind = kinds.get(cls, f"{cls.__module__}:{cls.__qualname__}")
        fields = {
            name: _plain_default(getattr(value, name)) for name in constructor_parameters(cls)
        }
        return {"kind": kind, **fields}
    if eqx.is_array(value) or isinstance(value, np.ndarray | np.generic):
        return np.asarray(value).tolist()
    if isinstance(value, tuple | list):
        return [_plain_default(item) for item in value]
    if callable(value):
        return f"{value.__module__}:{value.__qualname__}"
    return value


def _resolved_table(cls: type, table: dict) -> dict:
    """`table` as `cls`'s constructor receives it from the config builder, every key it leaves
    out filled in with the constructor's default (None: the component's own choice, such as
    diffrax's first step), every component table resolved in turn."""
    factories = {
        f.name: f.default_factory
        for f in dataclasses.fields(cls)
        if f.default_factory is not dataclasses.MISSING
    }
    out = {}
    for name, parameter in constructor_parameters(cls).items():
        registry = registry_of(parameter.annotation)
        if name in table:
            value = table[name]
            out[name] = value if registry is None else _resolved_component(registry, value)
        elif name in factories:
            out[name] = _plain_default(factories[name]())
        elif parameter.default is not inspect.Parameter.empty:
            out[name] = _plain_default(parameter.default)
    return out


def _resolved_component(registry: dict[str, type], value) -> dict:
    """A component's table (or bare kind name) with every default, its `kind` as written."""
    table = {"kind": value} if isinstance(value, str) else value
    kind = table["kind"]
    if is_import_path(kind):
        base = next(b for b, r in REGISTRIES.items() if r is registry)
        cls = import_kind("kind", kind, base)
    else:
        cls = registry[kind]
    return {"kind": kind, **_resolved_table(cls, {k: v for k, v in table.items() if k != "kind"})}


def resolved_config(config: Study) -> dict:
    """The config as the builder resolved it: the tables of `config.raw` (`extends` and
    `--set` applied) with every key a table leaves out filled in with the default its
    constructor took (`sim.max_steps`, `metrics.settle_fraction`, the loop components' gains,
    the absent components' `kind = "none"` tables); None where the default is to leave the
    choice to the component. Keys as in a config file. A study built in Python (no tables)
    gets its objects' values instead."""
    raw = config.raw
    tables = {k: v for k, v in raw.items() if k not in STUDY_KEYS}
    if tables:
        loop = _resolved_table(ClosedLoop, tables)
    else:
        loop = _values(config.loop) if isinstance(config.loop, ClosedLoop) else {}
    sim = _resolved_table(SimulationSettings, raw["sim"]) if "sim" in raw else _values(config.sim)
    return {
        "description": config.description,
        "plugins": list(raw.get("plugins", [])),
        **loop,
        "sim": sim,
        "metrics": _resolved_table(MetricSettings, raw["metrics"])
        if "metrics" in raw
        else _values(config.metrics),
    }


def _values(module) -> dict:
    """A built Module's constructor arguments as JSON values (`_plain_default`)."""
    return {
        name: _plain_default(getattr(module, name)) for name in constructor_parameters(type(module))
    }


# The `units` of a variable whose component declares none (and of each such channel).
UNKNOWN_UNITS = "unknown"


def _axis_names(dimension: str, count: int) -> list[str]:
    """The names of the `count` channel axes of a signal on `dimension`: `dimension`, then
    `<dimension>_column` for a matrix, or `<dimension>_2`, `<dimension>_3`, ... beyond."""
    if count == 2:
        return [dimension, f"{dimension}_column"]
    return [dimension] + [f"{dimension}_{k}" for k in range(2, count + 1)]


class ChannelLayout:
    """The dimensions of the trajectory's variables and their label coordinates: a signal
    whose component declares a `Dimension` goes on it, shared with the other signals on it,
    unless its size or labels disagree with those the dimension already has, where it gets
    dimensions of its own (`<variable>_dim1`, ...), as a signal that declares none."""

    def __init__(self):
        self.labels: dict[str, tuple[str, ...]] = {}
        self.coords: dict[str, tuple] = {}

    def channel_dims(self, name: str, shape: tuple[int, ...], observable: Observable) -> list:
        """The names of the channel axes of variable `name` (of channel shape `shape`),
        adding their coordinates where they are new."""
        dimension = observable.dimension
        if dimension is not None and shape:
            names = _axis_names(dimension.name, len(shape))
            labels = [dimension.coordinate_labels(n) for n in shape]
            if all(self.labels.get(d, ls) == ls for d, ls in zip(names, labels, strict=True)):
                for k, (dim, dim_labels) in enumerate(zip(names, labels, strict=True)):
                    long_name = dimension.long_name + (" (column)" if k else "")
                    self._add(dim, dim_labels, long_name)
                return names
        names = [f"{name}_dim{k}" for k in range(1, len(shape) + 1)]
        for dim, n in zip(names, shape, strict=True):
            self._add(dim, observable.channel_labels(n), f"channel of {observable.long_name}")
        return names

    def _add(self, dim: str, labels: tuple[str, ...], long_name: str) -> None:
        if dim not in self.labels:
            self.labels[dim] = labels
            self.coords[dim] = (dim, list(labels), {"long_name": long_name, "units": "1"})


def _variable(name, leading, value, observable: Observable, layout: ChannelLayout):
    """`(dims, value, attrs)` of variable `name` on the dimensions `leading` (`time`) and its
    channel dimensions (`ChannelLayout`), with the CF attributes `long_name` and `units` (one unit;
    the channels' units joined by commas where they differ, which then are also the
    coordinate `<name>_units`; `unknown` where not declared), its channel labels
    (`channel_labels`), and `sign_convention` and `estimate_of` where declared."""
    shape = value.shape[len(leading) :]
    dims = [*leading, *layout.channel_dims(name, shape, observable)]
    attrs = {"long_name": observable.long_name}
    units = [unit or UNKNOWN_UNITS for unit in observable.channel_units(shape[0] if shape else 1)]
    if len(set(units)) <= 1:  # one unit, or no channels
        attrs["units"] = units[0] if units else UNKNOWN_UNITS
    else:
        attrs["units"] = ", ".join(units)
        if len(shape) == 1:
            layout.coords[f"{name}_units"] = (
                dims[len(leading)],
                units,
                {"long_name": f"units of each channel of {name}", "units": "1"},
            )
    if len(shape) == 1 and shape[0] > 0:
        attrs["channel_labels"] = list(observable.channel_labels(shape[0]))
    if observable.sign_convention is not None:
        attrs["sign_convention"] = observable.sign_convention
    if observable.estimates is not None:
        attrs["estimate_of"] = f"signals.{observable.estimates}"
    return dims, value, attrs


def _ideal_weights(run: RunResult, known: dict[str, Observable]):
    """The ideal weights of the metric settings as `(name, value, observable)`, on the critic
    weights' dimension; None without them or without critic weights (as in `metrics.json`)."""
    ideal = run.config.metrics.ideal_weights
    critic = known.get("state.learner.critic_weights")
    if ideal is None or critic is None:
        return None
    dimension = WEIGHT if critic.dimension is None else critic.dimension
    observable = Observable(
        "ideal weights W* ([metrics] ideal_weights)", "1", "W", dimension=dimension
    )
    return "ideal_weights", np.asarray(ideal, dtype=float), observable


def trajectory_dataset(run: RunResult) -> xr.Dataset:
    """The trajectory as a self-describing xarray Dataset (written as netCDF), following the
    CF conventions (`Conventions = "CF-1.10"`).

    Variables on `time` (the output grid): every state leaf (`plant.q`, `learner.critic_weights`,
    ...), every algebraic signal (`signals.plant_input`, `signals.robust_term`, ...) and,
    where the error system `tracks` a plant coordinate, the reference position
    `signals.reference_position` (its attribute `reference_of` names that coordinate); on
    `sample_time` (the metric grid): the sampled tracking error and plant input, on the
    channel dimensions of `signals.tracking_error` and `signals.plant_input`; with the metric
    settings' ideal weights and a learner with critic weights, `ideal_weights`. Each variable
    has the `long_name`, `units` and channel labels its component declares (`observables`),
    and lies on the `Dimension` it declares, shared with the signals of the same meaning
    (`joint`, `axis`, `weight`, ...; see `ChannelLayout`), every dimension with its labels as a
    coordinate; an estimate names what it estimates in `estimate_of`, an error its sign in
    `sign_convention`. The attributes hold the config as given (`config`, as in
    `config.toml`), the config with every default filled in (`resolved_config`), the metrics
    and the provenance (`provenance_attrs`).
    """
    import xarray as xr  # imported here: it is slow to import and not needed to simulate

    traj, loop = run.trajectory, run.loop
    known = observables(loop)
    generic = Observables()
    leaves = [*named_leaves(traj.states, "state"), *named_leaves(run.signals, "signals")]
    tracks = loop.error_system.tracks if isinstance(loop, ClosedLoop) else None
    if tracks is not None:
        position = jax.vmap(lambda z: loop.reference.signals(z).position)(traj.states.reference)
        leaves.append(("signals.reference_position", position))
    data, layout = {}, ChannelLayout()
    for name, leaf in leaves:
        value = np.asarray(leaf)
        if value.ndim == 0 or value.shape[0] != traj.ts.shape[0]:
            continue
        observable = known.get(name) or generic[name]
        data[name] = _variable(name, ["time"], value, observable, layout)
    if "signals.reference_position" in data:
        data["signals.reference_position"][2]["reference_of"] = f"state.plant.{tracks}"
    # The metric samples lie on the channel dimensions of the signals they sample, so that
    # `sample.tracking_error` aligns with `signals.tracking_error` by label.
    for name, value in (
        ("sample.tracking_error", traj.tracking_error),
        ("sample.plant_input", traj.plant_input),
    ):
        value = np.asarray(value)
        observable = known.get(name) or generic[name]
        signal = data.get(name.replace("sample.", "signals.", 1))
        if signal is not None and signal[1].shape[1:] == value.shape[1:]:
            dims, _, attrs = _variable(name, ["sample_time"], value, observable, ChannelLayout())
            data[name] = (["sample_time", *signal[0][1:]], value, attrs)
        else:
            data[name] = _variable(name, ["sample_time"], value, observable, layout)
    ideal = _ideal_weights(run, known)
    if ideal is not None:
        name, value, observable = ideal
        data[name] = _variable(name, [], value, observable, layout)
    coords = dict(layout.coords)
    coords["time"] = ("time", np.asarray(traj.ts), {"long_name": "time", "units": "s"})
    coords["sample_time"] = (
        "sample_time",
        np.asarray(traj.sample_ts),
        {"long_name": "time of the metric samples", "units": "s"},
    )
    attrs = {
        "Conventions": CONVENTIONS,
        "title": run.config.description,
        "source": "robust-adp",
        "config": json.dumps(run.config.raw),
        "resolved_config": json.dumps(resolved_config(run.config)),
        "metrics": json.dumps(run.metrics),
        **provenance_attrs(),
    }
    return xr.Dataset(data, coords=coords, attrs=attrs)


# What a run directory holds (`write_run`, `_figures.plot_run`; `.partial` is the temporary
# name of earlier versions): a directory holding anything else is not replaced.
RUN_FILES = (
    "config.toml",
    "metrics.json",
    "trajectory.nc",
    "*.png",
    "*.pdf",
    "*.svg",
    "*.partial",
)


def replace_problem(out_dir: Path) -> str | None:
    """Why `write_run` would refuse to replace `out_dir` (None if it would: absent, empty or a
    run directory)."""
    entry = foreign_entry(out_dir, RUN_FILES)
    if entry is None:
        return None
    return f"holds {entry}, which is not part of a run directory; use another --out or remove it"


def write_files(
    run: RunResult, out_dir: Path, *, figures: bool = True, figure_format: str = "png"
) -> xr.Dataset:
    """Write `config.toml`, `metrics.json`, `trajectory.nc` and the figures (as
    `figure_format`: png, pdf or svg) into the existing directory `out_dir`; returns the
    dataset of `trajectory.nc`."""
    out_dir = Path(out_dir)
    (out_dir / "config.toml").write_text(tomli_w.dumps(run.config.raw))
    (out_dir / "metrics.json").write_text(json.dumps(run.metrics, indent=2) + "\n")
    dataset = trajectory_dataset(run)
    write_netcdf(out_dir / "trajectory.nc", dataset)
    if figures:
        from ._figures import plot_run

        phases.enter("drawing", "the figures", shown=False)
        plot_run(dataset, run.metrics, out_dir, figure_format)
    return dataset


def write_run(
    run: RunResult, out_dir: Path, *, figures: bool = True, figure_format: str = "png"
) -> Path:
    """Write the run directory `out_dir`: `config.toml`, `metrics.json`, `trajectory.nc` and
    the figures (as `figure_format`: png, pdf or svg).

    The directory is written whole or not at all: its files go into a fresh directory beside
    it, which then replaces it in one rename (`_atomic.atomic_directory`), so `out_dir` holds
    either the earlier run or this one at every moment, also after an interruption. A
    directory holding anything but a run's files is not replaced (`ValueError`)."""
    problem = replace_problem(out_dir)
    if problem is not None:
        raise ValueError(f"{out_dir}: {problem}")
    with atomic_directory(out_dir) as tmp:
        write_files(run, tmp, figures=figures, figure_format=figure_format)
    return Path(out_dir)
