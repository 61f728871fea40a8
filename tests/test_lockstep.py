"""Lockstep batches: the step is decided by the worst live variant's own error norm, every
variant is as accurate as when integrated alone, and a diverged variant is contained."""

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import robust_adp as radp
from robust_adp.engine._lockstep import LockstepController, lane_max_rms_norm, simulate_lockstep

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
def independent(loops, t1, options):
    return eqx.filter_vmap(lambda loop: radp.simulate(loop, t1, **options))(loops)


def _weights(traj):
    return np.asarray(traj.final_state.learner.critic_weights)


@pytest.fixture(scope="module")
def reference():
    """The three variants on their own steps, and the truth (Dopri8 at 1e-12)."""
    loops = _stack(_variants())
    options = _arm.settings("arm_rise")
    tight = _arm.solver(solver="dopri8", rtol=1e-12, atol=1e-12)
    truth = _weights(independent(loops, T1, tight))
    alone = independent(loops, T1, options)
    return truth, alone, np.linalg.norm(_weights(alone) - truth, axis=1)


def test_every_variant_is_as_accurate_as_when_integrated_alone(reference):
    truth, alone, error_alone = reference
    together = lockstep(_stack(_variants()), T1, **_arm.settings("arm_rise"))
    assert bool(jnp.all(together.ok))
    error_together = np.linalg.norm(_weights(together) - truth, axis=1)
    # The common step is accepted only when every variant's local error is within tolerance,
    # so no variant takes a longer step than its own controller would from the same state, and
    # over this short span each variant's global error is of the order of its own solo error.
    # It is not always smaller (the step sequence differs, and the exact sgn switching makes
    # the error irregular in the step size): within 2x of its own. Here the ratios are
    # 0.07-0.6. A norm pooled over the variants allows longer steps than a variant's own
    # controller would take: the variant with the smallest solo error (1.5e-5, the others
    # 1.5e-4 and 3.8e-3) then ends at 2.5x it, 10x with a mean over the variants.
    assert np.all(error_together <= 2.0 * error_alone)
    # Shared steps: at least as many as the variant that needed the most on its own.
    assert int(together.num_steps[0]) >= 0.95 * int(alone.num_accepted_steps.max())
    # Same shapes and sampling as vmap of simulate.
    assert together.tracking_error.shape == alone.tracking_error.shape
    np.testing.assert_array_equal(together.sample_ts, alone.sample_ts)


def test_a_diverged_variant_does_not_spoil_the_others(reference):
    truth, _, error_alone = reference
    good = _variants()
    bad = eqx.tree_at(lambda l: l.learner.kc, good[0], jnp.asarray(jnp.nan))
    with_bad = lockstep(_stack([good[0], bad, good[2]]), T1, **_arm.settings("arm_rise"))
    assert not np.all(np.isfinite(_weights(with_bad)[1]))
    # The diverged variant is left out of the error norm (a NaN norm would reject every step
    # until the step limit), and the others are as accurate as alone.
    assert bool(jnp.all(with_bad.ok))
    error = np.linalg.norm(_weights(with_bad)[[0, 2]] - truth[[0, 2]], axis=1)
    assert np.all(error <= 2.0 * error_alone[[0, 2]])


def test_a_variant_batched_with_dead_variants_takes_exactly_its_solo_steps(reference):
    """With its batch-mates dead from the start (not finite initial state), every step's
    decision is made by the variant's own error norm alone: the same steps, accepted and
    rejected, as its solo solve, and the same solution. A norm pooled over the batch (or a mean
    over the variants) averages the variant's error with the dead ones' zeros, takes longer
    steps and moves the solution by a large fraction of its solo error."""
    _, alone, error_alone = reference
    loops = _variants()
    dead = eqx.tree_at(lambda l: l.initial.q, loops[0], jnp.full(2, jnp.nan))
    for i, loop in enumerate(loops):
        traj = lockstep(_stack([loop, dead, dead]), T1, **_arm.settings("arm_rise"))
        assert bool(traj.ok[0])
        assert not np.all(np.isfinite(_weights(traj)[1]))
        assert not np.all(np.isfinite(_weights(traj)[2]))
        assert int(traj.num_accepted_steps[0]) == int(alone.num_accepted_steps[i])
        assert int(traj.num_rejected_steps[0]) == int(alone.num_rejected_steps[i])
        # Same steps, same arithmetic: the solo weights up to rounding (bit for bit on a CPU),
        # so the error is its solo error. 1e-3 of that leaves room for rounding; a pooled norm
        # moves the weights by 0.7-3.4x the solo error.
        difference = np.linalg.norm(_weights(traj)[0] - _weights(alone)[i])
        assert difference <= 1e-3 * error_alone[i]


# The step-size decision on synthetic batches (leading axis = variant), no simulation.
RTOL = ATOL = 1e-6
DEAD_DT = 1e-9
ERROR_ORDER = 5.0
SAFETY = 0.9
FACTORMIN = 0.2


def _controller():
    pid = dfx.PIDController(
        rtol=RTOL,
        atol=ATOL,
        pcoeff=0.0,
        icoeff=1.0,
        safety=SAFETY,
        factormin=FACTORMIN,
        factormax=10.0,
        norm=lane_max_rms_norm,
    )
    return LockstepController(pid, dead_dt=DEAD_DT)


def _batch(per_variant):
    """A batched pytree of two leaves (3 and 1 entries per variant), every entry of variant i
    equal to per_variant[i]."""
    values = np.asarray(per_variant, dtype=float)
    return {"a": np.repeat(values[:, None], 3, axis=1), "b": values}


@jax.jit
def _adapt(y0, y1, error, t0, dt):
    controller = _controller()
    _, state = controller.init(None, t0, t0 + dt, y0, dt, None, None, ERROR_ORDER)
    accept, next_t0, next_t1, _, _, _ = controller.adapt_step_size(
        t0, t0 + dt, y0, y1, None, error, ERROR_ORDER, state
    )
    return accept, next_t0, next_t1


def _decide(y0, y1, error, dt, t0=0.0):
    """The controller's decision on one trial step: (accepted, next t0, next step)."""
    accept, next_t0, next_t1 = _adapt(y0, y1, error, jnp.asarray(t0), jnp.asarray(dt))
    return bool(accept), float(next_t0), float(next_t1 - next_t0)


_norm = jax.jit(lane_max_rms_norm)


def _without(tree, lane):
    return jax.tree.map(lambda x: np.delete(x, lane, axis=0), tree)


def test_lane_max_rms_norm_is_the_largest_variant_rms_not_a_pooled_one():
    entries = np.array([[0.3, -0.4, 0.5, 0.1], [1.5, -1.5, 1.5, 1.5], [1e-3] * 4, [0.0] * 4])
    per_variant = np.sqrt(np.mean(entries**2, axis=1))
    norm = float(_norm({"a": entries[:, :3], "b": entries[:, 3]}))
    np.testing.assert_allclose(norm, 1.5, rtol=1e-14)
    np.testing.assert_allclose(norm, per_variant.max(), rtol=1e-14)
    # The construction: one variant over 1, and both an RMS over all entries and the mean of
    # the variants' RMS under 1 (they would accept what the worst variant rejects).
    assert np.sqrt(np.mean(entries**2)) < 1.0
    assert per_variant.mean() < 1.0
    # One variant's error not finite: so is the norm.
    for bad in (np.inf, np.nan):
        with_bad = entries.copy()
        with_bad[2, 1] = bad
        assert not np.isfinite(float(_norm({"a": with_bad[:, :3], "b": with_bad[:, 3]})))


def test_one_variant_over_tolerance_rejects_the_step_and_sets_its_size():
    y0 = y1 = _batch([0.0] * 4)  # error scale: ATOL for every entry
    dt = 1e-3
    # Variant 1 at 1.5x tolerance, the others at 1e-3x: a pooled RMS (0.75) or a mean over
    # the variants (0.38) would accept.
    error = _batch(np.array([1e-3, 1.5, 1e-3, 1e-3]) * ATOL)
    accept, next_t0, next_dt = _decide(y0, y1, error, dt)
    assert not accept
    assert next_t0 == 0.0
    assert next_dt < dt
    # I-control on the worst variant's scaled error: dt * safety * error^(-1/order).
    np.testing.assert_allclose(next_dt, dt * SAFETY * 1.5 ** (-1.0 / ERROR_ORDER), rtol=1e-12)
    # Every variant within tolerance: accepted, the next step set by the worst (0.5).
    error = _batch(np.array([1e-3, 0.5, 1e-3, 1e-3]) * ATOL)
    accept, next_t0, next_dt = _decide(y0, y1, error, dt)
    assert accept
    assert next_t0 == dt
    np.testing.assert_allclose(next_dt, dt * SAFETY * 0.5 ** (-1.0 / ERROR_ORDER), rtol=1e-12)


def test_a_dead_variant_is_left_out_of_the_step_size_control():
    """A variant whose state is not finite does not take part: the decision is the one on the
    live variants alone, whatever its trial."""
    # The live variants' error scale is set by the trial (|y1| > |y0|): ATOL + 2 RTOL.
    scale = ATOL + 2.0 * RTOL
    y0 = _batch([1.0, 1.0, np.nan, 1.0])
    y1 = _batch([2.0, 2.0, np.nan, 2.0])
    error = _batch(np.array([0.8, 0.2, np.nan, 0.5]) * scale)
    dt = 1e-3
    decision = _decide(y0, y1, error, dt)
    assert decision[0]
    assert decision == _decide(*(_without(x, 2) for x in (y0, y1, error)), dt)
    # A dead variant with a finite error far over tolerance is left out just the same.
    error_big = _batch(np.array([0.8, 0.2, 1e3, 0.5]) * scale)
    assert _decide(y0, y1, error_big, dt) == decision


@pytest.mark.parametrize("where", ["candidate", "error"])
def test_a_non_finite_trial_above_dead_dt_is_a_failed_step(where):
    """A trial that is not finite at a step above `dead_dt` is an infinite error: the step is
    rejected and shrunk by `factormin`, as diffrax does for a failed step; at `dead_dt` or
    less the variant is dead and the live ones decide."""
    y0 = _batch([1.0, 1.0, 1.0])
    y1 = _batch([1.0, 1.0, 1.0])
    error = _batch([1e-3 * ATOL] * 3)  # tiny: accepted if the trial were finite
    if where == "candidate":
        y1["a"][1, 0] = np.inf
    else:
        error["a"][1, 0] = np.nan
    dt = 10 * DEAD_DT
    accept, next_t0, next_dt = _decide(y0, y1, error, dt)
    assert not accept
    assert next_t0 == 0.0
    np.testing.assert_allclose(next_dt, FACTORMIN * dt, rtol=1e-12)
    dt = DEAD_DT
    decision = _decide(y0, y1, error, dt)
    assert decision[0]
    assert decision == _decide(*(_without(x, 1) for x in (y0, y1, error)), dt)


@jax.jit
def _first_step(y0):
    term = dfx.ODETerm(lambda t, y, args: jax.tree.map(lambda x: -3.0 * x + 1.0, y))
    t1, _ = _controller().init(
        term, 0.0, 1.0, y0, None, None, lambda terms, t, y, args: terms.vf(t, y, args), 5
    )
    return t1


def test_the_first_step_is_guessed_from_the_finite_variants_only():
    y0 = _batch([1.0, 2.0, np.nan, 0.5])
    guess = float(_first_step(y0))
    assert np.isfinite(guess) and guess > 0
    assert guess == float(_first_step(_without(y0, 2)))
