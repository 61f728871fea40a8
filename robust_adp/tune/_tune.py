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
from .._leaf_path import LeafPath, leaf_path
from .._variant_checks import invalid_reason
from ..engine import (
    MetricSettings,
    SimulationSettings,
    Trajectory,
    compile_call,
    simulate,
)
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

    A forward-mode rollout over several scenarios (vmapped) integrates `tsit5` as
    `tsit5_unrolled` (the same steps, faster under vmap;
    `SimulationSettings.without_reverse_mode`); a single rollout keeps diffrax's Tsit5, which
    traces, compiles and runs a forward-mode gradient faster (docs/performance.md).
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
        vmapped = self.rows is not None and not self.loop.has_events
        self.sim = sim.without_reverse_mode() if gradient == "forward" and vmapped else sim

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
    """`objective_terms` of one rollout and objective, compiled once by `compile_call`
    (kept across processes where the application installed its cache): call it with values by label
    for the terms as NumPy arrays. `prepared` is the compiled call, `args(values)` its
    arguments."""

    def __init__(self, rollout: Rollout, objective: MetricObjective, metrics: MetricSettings):
        self._fixed = (rollout, objective, metrics)
        start = self.args(rollout.initial)
        self.prepared = compile_call(
            objective_terms,
            *start,
            eager=True,
            what="the forward rollout",
        )

    def args(self, values: dict) -> tuple:
        return (*self._fixed, {n: jnp.asarray(v, dtype=float) for n, v in values.items()})

    def __call__(self, values: dict) -> dict:
        return {k: np.asarray(v) for k, v in self.prepared(*self.args(values)).items()}


class RolloutLoss(eqx.Module):
    """The loss `tune` minimises: `aggregate` over the scenarios of `objective(trajectory)`
    (NaN for a failed rollout). A Module rather than a closure, so that the compiled gradient
    can be kept across processes.

    For a `MetricObjective` the loss is `sum_k weights[k] term_k / scale[k]` with `scale` an
    array field (one per term, in the objective's order; ones until `rescaled`), so that the
    normalised loss is the same compiled function as the unnormalised one, or with `targets`
    the weighted squared relative distance to them (`MetricObjective.of_terms`); the loss also
    returns each scenario's terms and solver steps (`aux`)."""

    rollout: Rollout
    objective: Callable = eqx.field(static=True)
    metrics: MetricSettings
    aggregate: str = eqx.field(static=True)
    scale: jax.Array

    def __init__(self, rollout, objective, metrics, aggregate):
        self.rollout, self.metrics, self.aggregate = rollout, metrics, aggregate
        terms = list(objective.weights) if isinstance(objective, MetricObjective) else []
        given = (objective.scale or {}) if isinstance(objective, MetricObjective) else {}
        self.scale = jnp.asarray([float(given.get(k, 1.0)) for k in terms], dtype=float)
        if isinstance(objective, MetricObjective):
            # The scale is this Module's array; the static objective keeps the weights only.
            objective = dataclasses.replace(objective, scale=None)
        self.objective = objective

    def _scenario(self, traj):
        objective = self.objective
        if isinstance(objective, MetricObjective):
            terms = objective.terms(traj, self.metrics)
            if objective.targets is not None:
                # Relative to the targets already: never scaled (`MetricObjective`).
                return objective.of_terms(terms), {**terms, "num_steps": traj.num_steps}
            names = list(objective.weights)  # the order of `scale` (a dict's leaves are sorted)
            weights = jnp.asarray([objective.weights[k] for k in names])
            value = jnp.sum(weights * jnp.stack([terms[k] for k in names]) / self.scale)
            return value, {**terms, "num_steps": traj.num_steps}
        value = jnp.asarray(objective(traj))
        if value.shape != ():
            raise TuneError(f"objective: must return a scalar, got shape {value.shape}")
        return masked(traj, value), {"num_steps": traj.num_steps}

    def __call__(self, values: dict, adjoint: dfx.AbstractAdjoint):
        reduce = jnp.max if self.aggregate == "max" else jnp.mean
        values, aux = self.rollout.map(self._scenario, values, adjoint)
        return reduce(values), aux

    def rescaled(self, aux) -> "RolloutLoss":
        """This loss with its `MetricObjective` normalised by the terms in `aux` (each
        scenario's, at the initial values), aggregated as the loss is: the initial loss is
        then the sum of the weights. `TuneError` where a term is not finite or is zero."""
        objective = self.objective
        terms = {k: v for k, v in aux.items() if k != "num_steps"}
        if not all(np.all(np.isfinite(v)) for v in terms.values()):
            raise TuneError("the rollout fails at the initial values; check the base config runs")
        scale = objective.with_scale(terms, self.aggregate).scale
        return eqx.tree_at(
            lambda loss: loss.scale, self, jnp.asarray([scale[k] for k in objective.weights])
        )

    def objective_with_scale(self):
        """The objective as it is minimised (a `MetricObjective` with its `scale`)."""
        if not isinstance(self.objective, MetricObjective):
            return self.objective
        scale = dict(zip(self.objective.weights, np.asarray(self.scale).tolist(), strict=True))
        return dataclasses.replace(self.objective, scale=scale)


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
    check_tolerance: float | None = None,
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
    - `iterations`, `checkpoints`, `rtol`, `gtol`, `patience`, `max_halvings`, `callback`,
      `check_tolerance` (compare the first gradient with central differences): as
      `minimise`.

    One function is compiled: the loss with its gradient. A normalised `MetricObjective`
    takes its scale from the terms of the first evaluation, then runs the same executable
    (its scale is an array argument). Each iteration's `aux` holds each scenario's terms
    (unweighted, unscaled) and solver steps.

    **Returns:**

    A `TuneResult`; its `loop` is `loop` with the best values set.
    """
    if aggregate not in ("mean", "max"):
        raise TuneError(f"aggregate: {aggregate!r} is not one of ['max', 'mean']")
    rollout = Rollout(loop, params, sim, scenarios, gradient)
    loss = RolloutLoss(rollout, objective, metrics, aggregate)
    normalise = (
        isinstance(objective, MetricObjective) and objective.normalise and objective.scale is None
    )
    result = minimise(
        loss,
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
        rescale=(lambda loss, aux: loss.rescaled(aux)) if normalise else None,
        check_tolerance=check_tolerance,
    )
    return dataclasses.replace(result, loop=rollout.loop_at(result.best))
