"""Lockstep batches: as accurate as independent solves, and a diverged variant is contained."""

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import robust_adp as radp
from robust_adp._lockstep import simulate_lockstep

from . import _arm

T1 = 0.3


def _variants():
    overrides = [("150.0", "2.0"), ("210.0", "5.0"), ("260.0", "6.0")]
    return [
        _arm.loop("arm_rise", f"controller.ks=[{ks}, {ks}]", f"controller.beta={beta}")
        for ks, beta in overrides
    ]


def _stack(loops):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *loops)


lockstep = eqx.filter_jit(simulate_lockstep)


@eqx.filter_jit
def independent(loops, t1, settings):
    return eqx.filter_vmap(lambda loop: radp.simulate(loop, t1, settings=settings))(loops)


def _weights(traj):
    return np.asarray(traj.final_state.learner.critic_weights)


@pytest.fixture(scope="module")
def reference():
    """The three variants on their own steps, and the truth (Dopri8 at 1e-12)."""
    loops = _stack(_variants())
    settings = _arm.settings("arm_rise")
    tight = dataclasses.replace(settings, solver="dopri8", rtol=1e-12, atol=1e-12)
    truth = _weights(independent(loops, T1, settings=tight))
    alone = independent(loops, T1, settings=settings)
    return truth, alone, np.linalg.norm(_weights(alone) - truth, axis=1)


def test_every_variant_is_as_accurate_as_when_integrated_alone(reference):
    truth, alone, error_alone = reference
    together = lockstep(_stack(_variants()), T1, settings=_arm.settings("arm_rise"))
    assert bool(jnp.all(together.ok))
    error_together = np.linalg.norm(_weights(together) - truth, axis=1)
    # The common step is accepted only when every variant's local error is within tolerance:
    # the global errors are of the order of the independent solves' (not always smaller; the
    # step sequence differs), here within 2x of the worst of them.
    assert np.all(error_together <= 2.0 * error_alone.max())
    # Shared steps: at least as many as the variant that needed the most on its own.
    assert int(together.num_steps[0]) >= 0.95 * int(alone.num_accepted_steps.max())
    # Same shapes and sampling as vmap of simulate.
    assert together.tracking_error.shape == alone.tracking_error.shape
    np.testing.assert_array_equal(together.sample_ts, alone.sample_ts)


def test_a_diverged_variant_does_not_spoil_the_others(reference):
    truth, _, error_alone = reference
    good = _variants()
    bad = eqx.tree_at(lambda l: l.learner.kc, good[0], jnp.asarray(jnp.nan))
    with_bad = lockstep(_stack([good[0], bad, good[2]]), T1, settings=_arm.settings("arm_rise"))
    assert not np.all(np.isfinite(_weights(with_bad)[1]))
    # The diverged variant is left out of the error norm (a NaN norm would reject every step
    # until the step limit), and the others are as accurate as alone.
    assert bool(jnp.all(with_bad.ok))
    error = np.linalg.norm(_weights(with_bad)[[0, 2]] - truth[[0, 2]], axis=1)
    assert np.all(error <= 2.0 * error_alone.max())
