"""`tune`: gradient descent on numeric leaves of a closed loop, through its rollouts."""

import dataclasses
from collections.abc import Callable

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .._abstract_closed_loop import AbstractClosedLoop
from .._axes import Axis, apply, variants
from .._export_cache import configured_directory, prepare
from .._leaf_path import LeafPath, leaf_path
from .._simulate import Trajectory, simulate
from .._variant_checks import invalid_reason
from ..config import MetricSettings, SimulationSettings
from ._objective import MetricObjective, masked
from ._optimise import Iteration, TuneError, TuneParameter, TuneResult, minimise


def _resolve(loop, parameter: TuneParameter) -> tuple[LeafPath, TuneParameter]:
    try:
        path = leaf_path(loop, parameter.path)
    except ValueError as error:
        raise TuneError(f"param {parameter.label!r}: {error}") from None
    if parameter.initial is None:
        value = np.asarray(path.get(loop), dtype=float)
        if np.any(value != value.ravel()[0]):
            element = parameter.path + ".0" * value.ndim
            raise TuneError(
                f"param {parameter.label!r}: the elements of {parameter.path} differ; tune one "
                f"(e.g. {element}) or give `initial`"
            )
        parameter = dataclasses.replace(parameter, initial=float(value.ravel()[0]))
    return path, parameter


class Rollout(eqx.Module):
    """The rollouts of a tuning problem as a function of the tuned values.

    Each parameter's path is resolved on `loop` and its initial value taken from it where not
    given; `loop` with those values is the start. Each scenario (a row of
    `_axes.variants(start, scenarios)`) is the start with the scenario's values set; the tuned
    values are set on top with `LeafPath.set`, inside the traced function, so the rollout is
    differentiated in them wherever they enter. Scenarios run under `jax.vmap` (`lax.map`
    where the loop has events: vmap would step every lane to the next event of any).

    A forward-mode rollout integrates `tsit5` as `tsit5_unrolled` (the same steps, faster
    under vmap; `SimulationSettings.without_reverse_mode`).
    """

    paths: tuple[LeafPath, ...] = eqx.field(static=True)
    parameters: tuple[TuneParameter, ...] = eqx.field(static=True)
    loop: AbstractClosedLoop
    scenario_paths: tuple[LeafPath, ...] = eqx.field(static=True)
    rows: np.ndarray | None
    scenarios: int = eqx.field(static=True)
    sim: SimulationSettings

    def __init__(
        self,
        loop: AbstractClosedLoop,
        params: list[TuneParameter],
        sim: SimulationSettings,
        scenarios: list[Axis] | None = None,
        gradient: str = "reverse",
    ):
        resolved = [_resolve(loop, p) for p in params]
        self.paths = tuple(path for path, _ in resolved)
        self.parameters = tuple(p for _, p in resolved)
        for parameter in self.parameters:
            parameter.check()  # its bounds first: a value out of them is not tried at all
        start = [p.initial for p in self.parameters]
        reason = invalid_reason(loop, list(self.paths), start)
        if reason:
            raise TuneError(f"param: the initial values are refused: {reason}")
        self.loop = apply(loop, self.paths, start)
        scenario_paths, self.rows = [], None
        if scenarios:
            try:
                _, scenario_paths, self.rows = variants(self.loop, list(scenarios))
            except ValueError as error:
                raise TuneError(f"scenarios: {error}") from None
            for row in self.rows:
                reason = invalid_reason(self.loop, scenario_paths, row)
                if reason:
                    raise TuneError(f"scenarios: a scenario is refused: {reason}")
        self.scenario_paths = tuple(scenario_paths)
        for i, a in enumerate(self.paths):
            for b in self.paths[i + 1 :] + self.scenario_paths:
                if a.overlaps(b):
                    raise TuneError(f"param {a.path!r}: overlaps {b.path!r} (tuned or a scenario)")
        self.scenarios = 1 if self.rows is None else len(self.rows)
        self.sim = sim.without_reverse_mode() if gradient == "forward" else sim

    @property
    def initial(self) -> dict[str, float]:
        return {p.label: p.initial for p in self.parameters}

    def loop_at(self, values: dict) -> AbstractClosedLoop:
        """The start loop with the tuned `values` (by label) set."""
        return apply(self.loop, self.paths, [values[p.label] for p in self.parameters])

    def map(self, fn: Callable[[Trajectory], object], values: dict, adjoint: dfx.AbstractAdjoint):
        """`fn(trajectory)` of every scenario at `values`, stacked along a leading axis."""
        start, sim = self.loop_at(values), self.sim

        def one(row):
            loop = start if row is None else apply(start, self.scenario_paths, row)
            options = sim.simulate_options() | {"output_dt": sim.t1 - sim.t0}
            traj = simulate(loop, sim.t1, adjoint=adjoint, **options)
            return fn(traj)

        if self.rows is None:
            return jax.tree.map(lambda x: jnp.asarray(x)[None], one(None))
        rows = jnp.asarray(self.rows)
        return jax.lax.map(one, rows) if start.has_events else jax.vmap(one)(rows)


def objective_terms(rollout: Rollout, objective: MetricObjective, metrics, values: dict) -> dict:
    """Every scenario's terms of `objective` and its solver steps (`num_steps`) at `values`
    (by label, arrays), in forward mode."""

    def terms(traj):
        return {**objective.terms(traj, metrics), "num_steps": traj.num_steps}

    return rollout.map(terms, values, dfx.ForwardMode())


class ForwardTerms:
    """`objective_terms` of one rollout and objective, compiled once as `_export_cache.prepare`
    does (kept across processes where a cache is configured): call it with values by label
    for the terms as NumPy arrays. `prepared` is the compiled call, `args(values)` its
    arguments."""

    def __init__(self, rollout: Rollout, objective: MetricObjective, metrics: MetricSettings):
        self._fixed = (rollout, objective, metrics)
        start = self.args(rollout.initial)
        self.prepared = prepare(
            objective_terms, *start, directory=configured_directory(), eager=True
        )

    def args(self, values: dict) -> tuple:
        return (*self._fixed, {n: jnp.asarray(v, dtype=float) for n, v in values.items()})

    def __call__(self, values: dict) -> dict:
        return {k: np.asarray(v) for k, v in self.prepared(*self.args(values)).items()}


class RolloutLoss(eqx.Module):
    """The loss `tune` minimises: `aggregate` over the scenarios of `objective(trajectory)`
    (NaN for a failed rollout). A Module rather than a closure, so that the compiled gradient
    can be kept across processes."""

    rollout: Rollout
    objective: Callable = eqx.field(static=True)
    metrics: MetricSettings
    aggregate: str = eqx.field(static=True)

    def _scalar(self, traj):
        objective = self.objective
        if isinstance(objective, MetricObjective):
            value = objective(traj, settings=self.metrics)
        else:
            value = objective(traj)
        value = jnp.asarray(value)
        if value.shape != ():
            raise TuneError(f"objective: must return a scalar, got shape {value.shape}")
        return masked(traj, value)

    def __call__(self, values: dict, adjoint: dfx.AbstractAdjoint) -> jax.Array:
        reduce = jnp.max if self.aggregate == "max" else jnp.mean
        return reduce(self.rollout.map(self._scalar, values, adjoint))


def tune(
    loop: AbstractClosedLoop,
    params: list[TuneParameter],
    objective: MetricObjective | Callable[[Trajectory], jax.Array],
    optimizer: optax.GradientTransformation | None = None,
    *,
    sim: SimulationSettings,
    metrics: MetricSettings = MetricSettings(),
    scenarios: list[Axis] | None = None,
    aggregate: str = "mean",
    gradient: str = "reverse",
    iterations: int = 50,
    checkpoints: int | None = None,
    rtol: float = 0.0,
    gtol: float = 0.0,
    patience: int = 3,
    max_halvings: int = 8,
    callback: Callable[[Iteration], None] | None = None,
) -> TuneResult:
    """Tune numeric leaves of a closed loop by gradient descent through its rollouts.

    The loss is `aggregate` over the scenarios of `objective(trajectory)`, each trajectory
    simulated from `sim.t0` to `sim.t1` with the tuned values set into the loop's leaves
    (`LeafPath.set`), so any numeric leaf can be tuned however it enters the loop: a gain, one
    element of a matrix, an initial covariance, an observer gain. A failed rollout (step
    limit, non-finite state) is a NaN loss, which the optimiser rejects (see `minimise`).

    **Arguments:**

    - `loop`: the closed loop (e.g. `load_config(...).loop` or `regulator(...)`).
    - `params`: the `TuneParameter`s (path, start, bounds, log).
    - `objective`: a `MetricObjective` (weighted metric terms, measured as `metrics` says), or
      any `objective(trajectory) -> scalar`.
    - `optimizer`: an optax optimiser (default `optax.adam(0.05)`).
    - `sim`: the time window, sampling and solver (`SimulationSettings`).
    - `metrics`: the error components and ideal weights of a `MetricObjective`'s terms.
    - `scenarios`: `_axes` axes (`Grid`, `Zip`, `MonteCarlo`) over other leaves of the loop:
      the robust option, every variant evaluated together (none: the loop alone).
    - `aggregate`: `"mean"` or `"max"` (the worst case) over the scenarios.
    - `gradient`: `"reverse"` (diffrax's recursive checkpointing; `checkpoints` per solve) or
      `"forward"` (`dfx.ForwardMode`, one tangent per parameter: cheaper for a few).
    - `iterations`, `checkpoints`, `rtol`, `gtol`, `patience`, `max_halvings`, `callback`:
      as `minimise`.

    **Returns:**

    A `TuneResult`; its `loop` is `loop` with the best values set.
    """
    if aggregate not in ("mean", "max"):
        raise TuneError(f"aggregate: {aggregate!r} is not one of ['max', 'mean']")
    rollout = Rollout(loop, params, sim, scenarios, gradient)
    if isinstance(objective, MetricObjective) and objective.normalise and objective.scale is None:
        terms = ForwardTerms(rollout, objective, metrics)(rollout.initial)
        terms.pop("num_steps")
        objective = objective.with_scale(terms, aggregate)
    result = minimise(
        RolloutLoss(rollout, objective, metrics, aggregate),
        list(rollout.parameters),
        optimizer=optimizer,
        iterations=iterations,
        gradient=gradient,
        checkpoints=checkpoints,
        rtol=rtol,
        gtol=gtol,
        patience=patience,
        max_halvings=max_halvings,
        callback=callback,
    )
    return dataclasses.replace(result, loop=rollout.loop_at(result.best))
