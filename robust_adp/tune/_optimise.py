"""Gradient-based tuning of a few parameters of a rollout with optax."""

import dataclasses
import hashlib
import math
import time
from collections.abc import Callable
from typing import Any

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from .. import phases
from ..engine import compile_call


class TuneError(ValueError):
    """A bad tuning problem; `str(error)` is one line naming what is wrong."""


@dataclasses.dataclass(frozen=True)
class TuneParameter:
    """One tuned parameter: the leaf it sets, its starting value and bounds.

    `path` is a dotted path to a numeric leaf of the loop (`"controller.ks"`,
    `"error_system.a1.0.0"`, `"learner.covariance0"`); the value is a scalar, broadcast into
    every element the path selects. `initial` defaults to the loop's own value (its elements
    must then be equal). With `log = True` the optimiser works on `log(value)`: the value
    stays positive and the learning rate is a relative step (0.05 is about 5 % per
    iteration). The box `[lower, upper]` is enforced by projection after every step (in log
    space for a log parameter), so every iterate satisfies it. `name` labels the parameter in
    the history (default: `path`); for `minimise`, `path` is only a name.
    """

    path: str
    initial: float | None = None
    lower: float = -math.inf
    upper: float = math.inf
    log: bool = False
    name: str | None = None

    @property
    def label(self) -> str:
        return self.name or self.path

    def check(self) -> None:
        name = self.label
        if self.initial is None or not math.isfinite(self.initial):
            raise TuneError(f"{name}: initial value {self.initial} is not finite")
        if not self.lower <= self.initial <= self.upper:
            raise TuneError(
                f"{name}: initial value {self.initial:g} is outside "
                f"[{self.lower:g}, {self.upper:g}]"
            )
        if self.log and not self.initial > 0:
            raise TuneError(f"{name}: a log parameter needs a positive value, got {self.initial:g}")
        if self.log and self.upper <= 0:
            raise TuneError(f"{name}: a log parameter needs a positive upper bound")


@dataclasses.dataclass(frozen=True)
class GradientCheck:
    """The gradient at the initial values against central differences of the loss, in the
    optimiser's coordinates (log(value) for a log parameter), each a difference of two
    evaluations at `+- step` along one direction.

    - `direction`: the unit direction first compared (random, by the parameters' names; only
      the free ones, away from their bounds), `along_direction` the gradient's derivative
      along it and `central_difference` the difference quotient's.
    - `disagreement`: their difference relative to the larger of the two (at least a tenth
      of the gradient's norm); `agrees` when it is at most `tolerance`.
    - `by_parameter`: where they disagree, the same along each free parameter, by name:
      `(gradient, central difference)`; empty when they agree.
    - `skipped`: why nothing was compared (every parameter on a bound), else None.
    """

    tolerance: float
    step: float
    direction: dict[str, float]
    along_direction: float
    central_difference: float
    disagreement: float
    by_parameter: dict[str, tuple[float, float]]
    skipped: str | None = None

    @property
    def agrees(self) -> bool:
        return self.skipped is None and self.disagreement <= self.tolerance

    def disagreeing(self) -> list[str]:
        """The parameters whose derivatives disagree by more than `tolerance` of the larger
        of the two (components below 1e-3 of the largest are not judged)."""
        largest = max((max(abs(g), abs(c)) for g, c in self.by_parameter.values()), default=0.0)
        out = []
        for name, (g, c) in self.by_parameter.items():
            size = max(abs(g), abs(c))
            if size > 1e-3 * largest and abs(g - c) > self.tolerance * size:
                out.append(name)
        return out


@dataclasses.dataclass
class Iteration:
    """One accepted iterate: `loss`, `values` by name, the `gradient` by name and its free norm
    (both in the optimiser's coordinates: d loss / d log(value) for a log parameter), the step
    scale that was accepted (1 unless halved after non-finite trials), the number of rejected
    trials before it, and the wall time of the iteration. `aux` is what the loss returned
    beside its value (for `tune`: each scenario's terms and solver steps), as NumPy arrays;
    `check` the `GradientCheck` of iteration 0 where one was asked for."""

    iteration: int
    loss: float
    values: dict[str, float]
    gradient: dict[str, float]
    gradient_norm: float
    step_scale: float
    rejected: int
    seconds: float
    aux: Any = None
    check: GradientCheck | None = None


@dataclasses.dataclass
class TuneResult:
    """What `tune` and `minimise` return.

    - `best`: the values with the lowest loss seen (the ones to use), `best_loss`.
    - `history`: every accepted iterate, iteration 0 being the start.
    - `status`: `converged` (the last iterate's loss is within `rtol` of `best_loss` and
      its relative loss change stayed below `rtol` for `patience` iterations or its free
      gradient norm is below `gtol`; never at a point worse than the best seen),
      `iterations` (the budget ran out, also when the run was held at a worse point, e.g.
      on a bound), `non_finite` (every halving of a step gave a non-finite loss or gradient;
      the last good values are kept) or `interrupted`.
    - `rejected`: the total number of rejected (non-finite) trial steps.
    - `compile_seconds`: the time to compile the gradient; `gradient`: `reverse`/`forward`;
      `temp_bytes`: the compiled gradient's temporary memory (XLA's memory analysis).
    - `loop`: from `tune`, the loop with the `best` values set (None from `minimise`).
    - `loss`: the loss minimised (after `rescale`).
    """

    best: dict[str, float]
    best_loss: float
    history: list[Iteration]
    status: str
    rejected: int
    compile_seconds: float
    gradient: str
    temp_bytes: int | None = None
    loop: Any = None
    loss: Any = None

    @property
    def best_iteration(self) -> "Iteration":
        """The first accepted iterate with the lowest loss (the one `best` holds)."""
        return min(self.history, key=lambda h: h.loss)

    @property
    def initial_loss(self) -> float:
        return self.history[0].loss

    @property
    def reduction(self) -> float:
        """Initial loss over best loss."""
        return self.initial_loss / self.best_loss if self.best_loss != 0 else math.inf


ADJOINTS = {
    "reverse": lambda checkpoints: dfx.RecursiveCheckpointAdjoint(checkpoints=checkpoints),
    "forward": lambda checkpoints: dfx.ForwardMode(),
}


def make_optimizer(name: str, settings: dict) -> optax.GradientTransformation:
    """An optax optimiser by name (`adam`, `sgd`, `lbfgs`, ...) with its keyword settings."""
    factory = getattr(optax, name, None)
    if not callable(factory):
        raise TuneError(f"optimizer.name: optax has no optimiser {name!r}")
    try:
        optimizer = factory(**settings)
    except TypeError as error:
        raise TuneError(f"optimizer: {name}: {error}") from None
    if not isinstance(optimizer, optax.GradientTransformation):
        raise TuneError(f"optimizer.name: optax.{name} is not an optimiser")
    return optimizer


def _finite(*values) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(v)))) for v in values)


def _values_of(z, bounds, names) -> dict:
    """The parameter values (by label) at the optimiser's coordinates `z`; `bounds` are the
    arrays `(logs, lower, upper)`."""
    logs, lower, upper = bounds
    # The clip only removes rounding (exp(log(upper)) can exceed `upper` by an ulp). Its
    # derivative is taken as the identity's: jnp.clip's is halved at a bound and zero past
    # it, which would halve or cancel the gradient of an iterate sitting on a bound.
    # exp only of the log coordinates: exp(z) of a plain value above 709 is inf, and
    # reverse mode pulls the unselected branch's zero cotangent back as 0 * inf = nan.
    raw = jnp.where(logs, jnp.exp(jnp.where(logs, z, 0.0)), z)
    theta = raw + jax.lax.stop_gradient(jnp.clip(raw, lower, upper) - raw)
    return {n: theta[i] for i, n in enumerate(names)}


def _value_and_gradient(loss, z, bounds, names, adjoint, gradient):
    """The loss at the optimiser's coordinates `z`, its gradient in them (reverse or forward
    mode, as `gradient` says) and what the loss returns beside its value (None for a loss that
    returns its value alone)."""

    def objective(z):
        out = loss(_values_of(z, bounds, names), adjoint)
        value, aux = out if isinstance(out, tuple) else (out, None)
        return value, (value, aux)

    if gradient == "reverse":
        (_, (value, aux)), grad = jax.value_and_grad(objective, has_aux=True)(z)
        return value, grad, aux
    grad, (value, aux) = jax.jacfwd(objective, has_aux=True)(z)
    return value, grad, aux


class _Evaluation:
    """The loss and its gradient at the optimiser's coordinates, compiled once for the loss's
    structure (`compile_call`: kept across processes where the application installed a cache and
    the loss can be described): a loss of the same structure with other array values (a
    rescaled objective) runs the same executable."""

    def __init__(self, loss, parameters: list[TuneParameter], gradient: str, checkpoints):
        self.names = tuple(p.label for p in parameters)
        logs = np.array([p.log for p in parameters])
        lower = np.array([p.lower for p in parameters], dtype=float)
        upper = np.array([p.upper for p in parameters], dtype=float)
        with np.errstate(divide="ignore"):
            self.z_lower = np.where(logs, np.log(np.maximum(lower, 0.0)), lower)
            self.z_upper = np.where(logs, np.log(upper), upper)
        initial = np.array([p.initial for p in parameters], dtype=float)
        self.z0 = jnp.asarray(np.where(logs, np.log(np.where(logs, initial, 1.0)), initial))
        self.bounds = (jnp.asarray(logs), jnp.asarray(lower), jnp.asarray(upper))
        self.fixed = (self.bounds, self.names, ADJOINTS[gradient](checkpoints), gradient)
        began = time.perf_counter()
        # Kept across processes where the application installed a cache and `loss` can be described
        # (a `tune` loss can; a closure cannot, and is traced in this process).
        self.compiled = compile_call(
            _value_and_gradient,
            loss,
            self.z0,
            *self.fixed,
            eager=True,
            what=f"the {gradient}-mode gradient",
        )
        self.compile_seconds = time.perf_counter() - began
        analysis = self.compiled.compiled.memory_analysis()
        self.temp_bytes = None if analysis is None else int(analysis.temp_size_in_bytes)

    def __call__(self, loss, z) -> tuple[float, np.ndarray, Any]:
        value, grad, aux = self.compiled(loss, jnp.asarray(z), *self.fixed)
        return float(value), np.asarray(grad), jax.tree.map(np.asarray, aux)

    def values(self, z) -> dict[str, float]:
        return {n: float(v) for n, v in _values_of(jnp.asarray(z), self.bounds, self.names).items()}


# The step of the central differences in the optimiser's coordinates: relative for a log
# parameter, scaled by the value's size (at least 1) for a plain one.
CHECK_STEP = 1e-3


def check_gradient(evaluate, loss, z, grad, tolerance: float) -> GradientCheck:
    """Compare `grad` (at the optimiser's coordinates `z`) with central differences of the
    loss, first along one random direction of the free parameters (those at least a step
    from their bounds), then, if they disagree by more than `tolerance` (relative), along
    each free parameter (`GradientCheck`). `evaluate(loss, z)` gives
    `(value, gradient, aux)`."""
    names = evaluate.names
    z = np.asarray(z, dtype=float)
    scale = np.where(np.asarray(evaluate.bounds[0]), 1.0, np.maximum(np.abs(z), 1.0))
    step = CHECK_STEP * scale
    free = (z - step >= evaluate.z_lower) & (z + step <= evaluate.z_upper)
    if not np.any(free):
        return GradientCheck(
            tolerance, CHECK_STEP, {}, 0.0, 0.0, 0.0, {}, "every parameter on a bound"
        )

    def difference(direction):
        # `direction` in units of each parameter's step
        plus = evaluate(loss, z + step * direction)[0]
        minus = evaluate(loss, z - step * direction)[0]
        return (plus - minus) / (2 * CHECK_STEP)

    # A direction drawn from the parameters' names: the same for every run of one problem.
    seed = int.from_bytes(hashlib.sha256("\0".join(names).encode()).digest()[:4], "little")
    direction = np.where(free, np.random.default_rng(seed).standard_normal(len(names)), 0.0)
    direction /= np.linalg.norm(direction)
    scaled = grad * step / CHECK_STEP  # the gradient in units of the steps
    along = float(scaled @ direction)
    central = difference(direction)
    # Relative to the derivative along the direction, or to a tenth of the gradient's norm
    # where the direction happens to be almost orthogonal to the gradient (there the quotient
    # is mostly the solver's noise).
    norm = float(np.linalg.norm(np.where(free, scaled, 0.0)))
    size = max(abs(central), abs(along), 0.1 * norm)
    disagreement = abs(central - along) / size if size > 0 else float(central != along)
    by_parameter = {}
    if not disagreement <= tolerance:
        for i, name in enumerate(names):
            if free[i]:
                unit = np.zeros(len(names))
                unit[i] = 1.0
                by_parameter[name] = (float(grad[i]), difference(unit) * CHECK_STEP / step[i])
    return GradientCheck(
        tolerance,
        CHECK_STEP,
        {n: float(d) for n, d in zip(names, direction, strict=True)},
        along,
        central,
        disagreement,
        by_parameter,
    )


def minimise(
    loss: Callable[[dict[str, jax.Array], dfx.AbstractAdjoint], jax.Array],
    parameters: list[TuneParameter],
    *,
    optimizer: optax.GradientTransformation | None = None,
    iterations: int = 50,
    gradient: str = "reverse",
    checkpoints: int | None = None,
    rtol: float = 0.0,
    gtol: float = 0.0,
    patience: int = 3,
    max_halvings: int = 8,
    callback: Callable[[Iteration], None] | None = None,
    rescale: Callable[[Any, Any], Any] | None = None,
    check_tolerance: float | None = None,
) -> TuneResult:
    """Minimise `loss` over `parameters` by projected gradient descent with optax.

    **Arguments:**

    - `loss`: `loss(values, adjoint) -> scalar`, a pure JAX function of the parameter values
      (a dict of scalars by label); it must pass `adjoint` to `simulate` (or `diffeqsolve`),
      which is how the gradient mode reaches the solver. A failed rollout should return NaN.
      It may return `(scalar, aux)`: `aux` (arrays) is kept in each `Iteration`.
    - `parameters`: the `TuneParameter`s, each with its `initial` value.
    - `optimizer`: an optax optimiser (default `optax.adam(0.05)`).
    - `iterations`: the most optimiser steps.
    - `gradient`: `"reverse"` (`jax.value_and_grad` with diffrax's recursive checkpointing:
      memory grows with `checkpoints`, not with the horizon) or `"forward"` (`jax.jacfwd`
      with `dfx.ForwardMode`: one tangent per parameter, cheaper for a few parameters).
    - `checkpoints`: reverse-mode checkpoints per solve (None: diffrax's default,
      about sqrt(2 max_steps)). With at least as many checkpoints as steps nothing is
      recomputed on the backward pass; memory is `checkpoints` copies of the solver state.
    - `rtol`, `gtol`, `patience`: stop with status `converged` once the relative loss
      change stayed below `rtol` for `patience` iterations, or the gradient norm (in the
      optimiser's coordinates, with components pinned at an active bound removed) is below
      `gtol`, each only at iterates whose loss is within `rtol` of the best loss seen
      (`loss - best_loss <= rtol * |best_loss|`; with `rtol = 0`, at the best loss itself).
      An iterate held on a bound (the projection returns the same point, so the loss change
      is 0) or at a stationary point worse than an earlier iterate is not converged; such a
      run goes on and may end with status `iterations`, `best` still being the best seen.
    - `max_halvings`: a trial step whose loss or gradient is not finite is rejected and
      halved, up to this many times; then the run stops with status `non_finite`, keeping the
      last good values. A non-finite value is never passed to the optimiser.
    - `callback`: called with every accepted `Iteration` (progress, writing files).
    - `rescale`: `rescale(loss, aux) -> loss`, called once with the `aux` at the initial
      values; the loss it returns (of the same structure, other array values: the
      normalisation of an objective) is the one minimised, by the same compiled function.
    - `check_tolerance`: compare the first gradient with central differences of the loss
      (`check_gradient`, two more evaluations, more where they disagree by more than this
      fraction of the gradient's norm); the `GradientCheck` is iteration 0's `check`.

    Every iterate satisfies the bounds: each optax update is followed by a projection onto
    the box (`optax.projections.projection_box`). The loss and its gradient are compiled once
    (and kept across processes where the application installed a cache): every evaluation, the
    rescaled loss's and the check's included, runs that executable.
    """
    if not parameters:
        raise TuneError("no parameters to tune")
    if gradient not in ADJOINTS:
        raise TuneError(f"gradient: {gradient!r} is not one of {sorted(ADJOINTS)}")
    names = [p.label for p in parameters]
    if len(set(names)) < len(names):
        raise TuneError(f"parameter {next(n for n in names if names.count(n) > 1)!r} appears twice")
    for parameter in parameters:
        parameter.check()
    evaluate = _Evaluation(loss, parameters, gradient, checkpoints)
    z_lower, z_upper = jnp.asarray(evaluate.z_lower), jnp.asarray(evaluate.z_upper)
    z = evaluate.z0

    def iterate(k, z, value, grad, aux, scale, rejected, began, check=None):
        gradient = {n: float(g) for n, g in zip(names, grad, strict=True)}
        norm = free_norm(z, grad)
        seconds = time.perf_counter() - began
        values = evaluate.values(z)
        return Iteration(k, value, values, gradient, norm, scale, rejected, seconds, aux, check)

    def free_norm(z, grad):
        # Components pinned at a bound with the gradient pushing outwards do not count.
        z = np.asarray(z)
        pinned = ((z <= evaluate.z_lower) & (grad > 0)) | ((z >= evaluate.z_upper) & (grad < 0))
        return float(np.linalg.norm(np.where(pinned, 0.0, grad)))

    optimizer = optax.adam(0.05) if optimizer is None else optimizer
    state = optimizer.init(z)
    phases.enter(
        "tuning",
        f"{phases.count(len(names), 'parameter')}, {phases.count(iterations, 'iteration')} at most",
    )
    began = time.perf_counter()
    value, grad, aux = evaluate(loss, z)
    if rescale is not None:
        loss = rescale(loss, aux)
        value, grad, aux = evaluate(loss, z)
    if not _finite(value, grad):
        raise TuneError(
            f"the loss or its gradient is not finite at the initial values {evaluate.values(z)} "
            "(a failed rollout? check the base config runs)"
        )
    check = None
    if check_tolerance is not None:
        check = check_gradient(evaluate, loss, z, grad, check_tolerance)
    history = [iterate(0, z, value, grad, aux, 1.0, 0, began, check)]
    if callback is not None:
        callback(history[-1])
    best_z, best_loss = z, value
    status, rejected_total, quiet = "iterations", 0, 0
    try:
        for k in range(1, iterations + 1):
            began = time.perf_counter()
            try:
                updates, new_state = optimizer.update(jnp.asarray(grad), state, z)
            except TypeError as error:  # e.g. optax.lbfgs wants value_fn for its line search
                raise TuneError(f"optimizer: cannot step with this optimiser ({error})") from None
            scale, rejected = 1.0, 0
            while True:
                trial = optax.projections.projection_box(z + scale * updates, z_lower, z_upper)
                trial_value, trial_grad, trial_aux = evaluate(loss, trial)
                if _finite(trial_value, trial_grad):
                    break
                rejected += 1
                if rejected > max_halvings:
                    break
                scale *= 0.5
            rejected_total += rejected
            if rejected > max_halvings:
                status = "non_finite"
                break
            previous = value
            z, value, grad, state = trial, trial_value, trial_grad, new_state
            history.append(iterate(k, z, value, grad, trial_aux, scale, rejected, began))
            if callback is not None:
                callback(history[-1])
            if value < best_loss:
                best_z, best_loss = z, value
            # Convergence is only declared at (within rtol of) the best loss seen: a point
            # that projection or momentum holds on a bound, or a worse stationary point, is not.
            near_best = value - best_loss <= rtol * abs(best_loss)
            quiet = quiet + 1 if near_best and abs(previous - value) <= rtol * abs(previous) else 0
            if near_best and (quiet >= patience or history[-1].gradient_norm <= gtol):
                status = "converged"
                break
    except KeyboardInterrupt:
        status = "interrupted"
    return TuneResult(
        best=evaluate.values(best_z),
        best_loss=best_loss,
        history=history,
        status=status,
        rejected=rejected_total,
        compile_seconds=evaluate.compile_seconds,
        gradient=gradient,
        temp_bytes=evaluate.temp_bytes,
        loss=loss,
    )
