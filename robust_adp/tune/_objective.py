"""Objectives of a tuning run: weighted metric terms of one trajectory."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .. import metrics as _metrics
from ..engine import MetricSettings, Trajectory
from ._optimise import TuneError


def _error(traj, settings):
    components = settings.error_components
    return traj.tracking_error if components is None else traj.tracking_error[:, list(components)]


def _ideal(traj, settings, term):
    if settings.ideal_weights is None:
        raise TuneError(f"objective.{term}: needs metrics.ideal_weights (the config has none)")
    if traj.final_state.learner is None:
        raise TuneError(f"objective.{term}: the loop has no learner")
    return jnp.asarray(settings.ideal_weights)


def _rmse(traj, settings):
    window = settings.rmse_window
    mask = None if window is None else _metrics.window_mask(traj.sample_ts, window)
    return _metrics.rmse(_error(traj, settings), reduction=settings.rmse_reduction, mask=mask)


def _energy(traj, settings):
    return _metrics.energy(traj.plant_input)


def _critic(traj, settings):
    ideal = _ideal(traj, settings, "critic_weight_error")
    return _metrics.weight_error(traj.final_state.learner.critic_weights, ideal)


def _actor(traj, settings):
    ideal = _ideal(traj, settings, "actor_weight_error")
    return _metrics.weight_error(traj.final_state.learner.actor_weights, ideal)


def _terminal(traj, settings):
    return jnp.linalg.norm(_error(traj, settings)[-1])


def _observer(traj, settings):
    if traj.final_state.observer is None:
        raise TuneError("objective.observer_error: the loop has no observer")
    return _metrics.rmse(traj.estimation_error)


TERMS = {
    "rmse": _rmse,
    "energy": _energy,
    "critic_weight_error": _critic,
    "actor_weight_error": _actor,
    "terminal_error": _terminal,
    "observer_error": _observer,
}
TERMS_DOC = {
    "rmse": "RMSE of the tracking error over the metric samples (3.44), as [metrics] defines it",
    "energy": "E_T, the sum of |tau| over the samples and channels (3.45)",
    "critic_weight_error": "|Wc(T) - W| against the config's ideal weights (3.46)",
    "actor_weight_error": "|Wa(T) - W| (3.46)",
    "terminal_error": "|e(T)|, the norm of the final tracking error",
    "observer_error": "RMS of Delta - Delta_hat (the NDO's estimation error)",
}


def masked(traj: Trajectory, value):
    """`value` (a pytree) where the rollout succeeded, NaN where it failed (step limit,
    non-finite state), so a failed rollout is a non-finite loss."""
    ok = traj.ok & traj.final_finite
    return jax.tree.map(lambda v: jnp.where(ok, v, jnp.nan), value)


def metric_terms(
    traj: Trajectory, names: list[str], settings: MetricSettings
) -> dict[str, jax.Array]:
    """The named terms (keys of `TERMS`) of one trajectory; NaN if the rollout failed."""
    return masked(traj, {k: TERMS[k](traj, settings) for k in names})


@dataclasses.dataclass(frozen=True)
class MetricObjective:
    """A weighted sum of metric terms: `sum_k weights[k] term_k / scale[k]`, or with
    `targets`, the weighted squared relative distance to them,
    `sum_k weights[k] ((term_k - targets[k]) / targets[k])^2`.

    The terms are the keys of `TERMS` (`rmse` (3.44), `energy` (3.45), `critic_weight_error`
    and `actor_weight_error` (3.46), `terminal_error`, `observer_error`), measured as the
    `MetricSettings` passed to `tune` say (error components, RMSE definition, ideal weights).
    With `normalise = True` and no `scale`, `tune` divides each term by its value at the
    initial parameters (aggregated over the scenarios as the loss is), so the weights are
    relative and the initial loss is their sum. `targets` (a nonzero value for every weighted
    term) makes the objective a distance to given values, for matching published numbers; its
    terms are relative to their targets already, so it takes neither `normalise` nor `scale`.
    """

    weights: dict[str, float]
    normalise: bool = False
    scale: dict[str, float] | None = None
    targets: dict[str, float] | None = None

    def __hash__(self):
        # A static argument of the compiled loss is hashed; the dicts by their items.
        def items(table):
            return None if table is None else tuple(sorted(table.items()))

        return hash((items(self.weights), self.normalise, items(self.scale), items(self.targets)))

    def __post_init__(self):
        unknown = sorted(set(self.weights) - set(TERMS))
        if unknown:
            raise TuneError(f"objective.{unknown[0]}: unknown term (one of {', '.join(TERMS)})")
        if any(not (w >= 0 and np.isfinite(w)) for w in self.weights.values()):
            raise TuneError("objective: the weights must be finite and non-negative")
        object.__setattr__(self, "weights", {k: w for k, w in self.weights.items() if w > 0})
        if not self.weights:
            raise TuneError(f"objective: give a positive weight to one of {', '.join(TERMS)}")
        if self.targets is not None:
            self._check_targets()

    def _check_targets(self):
        targets = dict(self.targets)
        for key, value in targets.items():
            if key not in self.weights:
                raise TuneError(f"objective.targets.{key}: a target for a term with no weight")
            if not (np.isfinite(value) and value != 0):
                raise TuneError(f"objective.targets.{key}: must be finite and nonzero, got {value}")
        missing = [k for k in self.weights if k not in targets]
        if missing:
            raise TuneError(f"objective.targets: no target for the weighted term {missing[0]}")
        if self.normalise or self.scale is not None:
            raise TuneError(
                "objective.normalise: not with targets (each term is relative to its target)"
            )
        object.__setattr__(self, "targets", {k: float(v) for k, v in targets.items()})

    def terms(self, traj: Trajectory, settings: MetricSettings) -> dict[str, jax.Array]:
        """The weighted terms of one trajectory, unweighted and unscaled."""
        return metric_terms(traj, list(self.weights), settings)

    def with_scale(self, terms: dict[str, np.ndarray], aggregate: str) -> "MetricObjective":
        """This objective normalised by `terms` (per scenario), aggregated as the loss is."""
        reduce = np.max if aggregate == "max" else np.mean
        scale = {k: float(reduce(terms[k])) for k in self.weights}
        zero = [k for k, v in scale.items() if not (v != 0 and np.isfinite(v))]
        if zero:
            raise TuneError(
                f"objective.normalise: {zero[0]} is {scale[zero[0]]:g} at the initial values"
            )
        return dataclasses.replace(self, scale=scale)

    def of_terms(self, terms: dict) -> jax.Array:
        """The objective's value at given terms (a dict by name, arrays or floats)."""
        if self.targets is not None:
            return sum(
                w * ((terms[k] - self.targets[k]) / self.targets[k]) ** 2
                for k, w in self.weights.items()
            )
        scale = self.scale or {}
        return sum(w * terms[k] / scale.get(k, 1.0) for k, w in self.weights.items())

    def __call__(self, traj: Trajectory, settings: MetricSettings) -> jax.Array:
        return self.of_terms(self.terms(traj, settings))
