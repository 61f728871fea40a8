"""Objective terms of a tuning run, from one trajectory."""

import jax
import jax.numpy as jnp

from .. import metrics


def _rmse(traj, components, ideal):
    error = traj.tracking_error if components is None else traj.tracking_error[:, components]
    return metrics.rmse(error)


def _energy(traj, components, ideal):
    return metrics.energy(traj.plant_input)


def _critic(traj, components, ideal):
    return metrics.weight_error(traj.final_state.learner.critic_weights, ideal)


def _actor(traj, components, ideal):
    return metrics.weight_error(traj.final_state.learner.actor_weights, ideal)


def _terminal(traj, components, ideal):
    error = traj.tracking_error if components is None else traj.tracking_error[:, components]
    return jnp.linalg.norm(error[-1])


def _observer(traj, components, ideal):
    return metrics.rmse(traj.estimation_error)


TERMS = {
    "rmse": _rmse,
    "energy": _energy,
    "critic_weight_error": _critic,
    "actor_weight_error": _actor,
    "terminal_error": _terminal,
    "observer_error": _observer,
}
TERMS_DOC = {
    "rmse": "RMSE of the tracking error over the metric samples (3.44)",
    "energy": "E_T, the sum of |tau| over the samples and channels (3.45)",
    "critic_weight_error": "|Wc(T) - W| against the config's ideal weights (3.46)",
    "actor_weight_error": "|Wa(T) - W| (3.46)",
    "terminal_error": "|e(T)|, the norm of the final tracking error",
    "observer_error": "RMS of Delta - Delta_hat (the NDO's estimation error)",
}


def rollout_terms(traj, names, components, ideal) -> dict[str, jax.Array]:
    """The named terms of one trajectory; NaN for all of them if the rollout failed (step
    limit, non-finite state), so a failed rollout is a non-finite loss. `num_steps` is added
    (not a term: it sizes the reverse-mode checkpoints)."""
    ok = traj.ok & traj.final_finite
    out = {k: jnp.where(ok, TERMS[k](traj, components, ideal), jnp.nan) for k in names}
    out["num_steps"] = jax.lax.stop_gradient(traj.num_steps)
    return out
