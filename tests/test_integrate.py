"""The integration loop of forward mode (`simulate(..., adjoint=dfx.ForwardMode())`,
`robust_adp/engine/_integrate.py`): against closed forms, the independent SciPy implementation and
diffrax's loop; its events inside the step, in one loop and in a lockstep batch; the
metrics' integrals beside the state."""

import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import robust_adp as radp
from robust_adp import learning, metrics
from robust_adp.engine._lockstep import simulate_lockstep

from . import _arm
from . import scipy_reference as ref
from .test_abstract_closed_loop import Decay

FORWARD = dfx.ForwardMode()
EXACT = dict(stepsize_controller=dfx.PIDController(rtol=1e-10, atol=1e-12), adjoint=FORWARD)
simulate = eqx.filter_jit(radp.simulate)
lockstep = eqx.filter_jit(simulate_lockstep)


def _stack(loops):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *loops)


def _decay_events(rate: float, t1: float = 1.0) -> np.ndarray:
    """`Decay`'s event times: `x = exp(-rate (t - t_k))` falls to 1/2 at `ln 2 / rate` apart."""
    return np.arange(1, int(np.floor(rate * t1 / np.log(2.0))) + 1) * np.log(2.0) / rate


def test_events_are_located_inside_the_step_and_the_solve_goes_on():
    rate = 2.0
    traj = simulate(Decay(rate=rate, reset=True), 1.0, **EXACT, output_dt=0.25)
    assert bool(traj.ok)
    times = _decay_events(rate)
    assert int(traj.num_events) == len(times)
    np.testing.assert_allclose(traj.event_times[: len(times)], times, rtol=1e-10)
    assert bool(jnp.all(jnp.isinf(traj.event_times[len(times) :])))
    last = np.concatenate([[0.0], times])
    t = np.asarray(traj.sample_ts)
    since = t - last[np.searchsorted(last, t, side="right") - 1]
    np.testing.assert_allclose(traj.tracking_error[:, 0], np.exp(-rate * since), rtol=1e-9)
    # The stored states on their own grid, and the final state, from the same dense output.
    t = np.asarray(traj.ts)
    since = t - last[np.searchsorted(last, t, side="right") - 1]
    np.testing.assert_allclose(traj.states[:, 0], np.exp(-rate * since), rtol=1e-9)


class DecayWithSwitch(Decay):
    """`Decay` whose rate triples at `switch` (a declared jump of the vector field)."""

    switch: float = eqx.field(static=True, default=0.3)

    def vector_field(self, t, state, args=None):
        return -jnp.where(t < self.switch, 1.0, 3.0) * self.rate * state

    def jump_times(self):
        return jnp.array([self.switch])


def test_a_jump_in_the_vector_field_is_stepped_to_and_restarted_from():
    """The steps end just before the jump and restart just after it with a fresh derivative
    (the first-same-as-last one is stale there): the solution is exact on both sides, and
    the jump costs no string of rejected steps."""
    loop = DecayWithSwitch(rate=2.0, reset=False)
    traj = simulate(loop, 1.0, **EXACT, output_dt=0.1)
    t = np.asarray(traj.ts)
    exact = np.where(t < 0.3, np.exp(-2.0 * t), np.exp(-0.6) * np.exp(-6.0 * (t - 0.3)))
    np.testing.assert_allclose(traj.states[:, 0], exact, rtol=1e-9)
    smooth = simulate(Decay(rate=2.0, reset=False), 1.0, **EXACT, output_dt=0.1)
    assert int(traj.num_rejected_steps) <= int(smooth.num_rejected_steps) + 2


def test_the_event_time_has_its_implicit_function_derivative():
    """x(1) = exp(-r (1 - t_K)) with t_K = K ln 2 / r, so x(1) = 2^K exp(-r) and
    dx(1)/dr = -x(1): the derivative through the event time (which moves with r) is exact
    only if the located time carries -(d cond / dr) / (d cond / dt)."""

    def final(rate):
        return simulate(Decay(rate=rate, reset=True), 1.0, **EXACT, output_dt=1.0).final_state[0]

    value, slope = jax.jvp(final, (2.0,), (1.0,))
    assert float(value) == pytest.approx(4.0 * np.exp(-2.0), rel=1e-9)
    assert float(slope) == pytest.approx(-float(value), rel=1e-7)


@pytest.fixture(scope="module")
def decay_batch():
    """Rates 2 and 3 together: events at ln2/2 apart and ln2/3 apart, both at ln 2."""
    rates = (2.0, 3.0)
    loops = _stack([Decay(rate=r, reset=True) for r in rates])
    return rates, lockstep(loops, 1.0, **EXACT, output_dt=0.25)


def test_a_lockstep_batch_applies_each_variants_own_events(decay_batch):
    rates, traj = decay_batch
    assert bool(jnp.all(traj.ok))
    for i, rate in enumerate(rates):
        times = _decay_events(rate)
        assert int(traj.num_events[i]) == len(times)
        # Each variant's crossings, the simultaneous one at ln 2 included.
        np.testing.assert_allclose(traj.event_times[i, : len(times)], times, rtol=1e-10)
        last = np.concatenate([[0.0], times])
        t = np.asarray(traj.sample_ts[i])
        since = t - last[np.searchsorted(last, t, side="right") - 1]
        np.testing.assert_allclose(traj.tracking_error[i, :, 0], np.exp(-rate * since), rtol=1e-9)


def test_crossings_of_two_variants_inside_one_step_are_each_their_own():
    """Rates 2 and 2 (1 + 1e-4): their crossings, 3.5e-5 s apart, fall inside one common
    step. The step stops at the earlier, only that variant jumps, and the other crosses in
    the next step: each variant's event times and solution are its own closed form."""
    rates = (2.0, 2.0 * (1 + 1e-4))
    traj = lockstep(_stack([Decay(rate=r, reset=True) for r in rates]), 1.0, **EXACT)
    assert bool(jnp.all(traj.ok))
    for i, rate in enumerate(rates):
        times = _decay_events(rate)
        assert int(traj.num_events[i]) == len(times)
        np.testing.assert_allclose(traj.event_times[i, : len(times)], times, rtol=1e-10)
        last = np.concatenate([[0.0], times])
        t = np.asarray(traj.sample_ts[i])
        since = t - last[np.searchsorted(last, t, side="right") - 1]
        np.testing.assert_allclose(traj.tracking_error[i, :, 0], np.exp(-rate * since), rtol=1e-9)


def test_a_variants_event_limit_fails_that_variant_alone(decay_batch):
    """Rate 2 needs two events, rate 3 four: with `max_events = 2` only the second fails,
    as it does alone, and the first ends as it does alone."""
    rates, unlimited = decay_batch
    loops = _stack([Decay(rate=r, reset=True) for r in rates])
    limited = lockstep(loops, 1.0, **EXACT, output_dt=0.25, max_events=2)
    assert [bool(ok) for ok in limited.ok] == [True, False]
    assert bool((limited.result == dfx.RESULTS.max_steps_reached)[1])
    alone = [simulate(Decay(rate=r, reset=True), 1.0, **EXACT, max_events=2) for r in rates]
    assert [bool(a.ok) for a in alone] == [True, False]
    np.testing.assert_allclose(limited.final_state[0], unlimited.final_state[0], rtol=1e-9)


@pytest.fixture(scope="module")
def arm_short():
    """The arm over 1 s at its shipped tolerance, through both integration loops."""
    loop = _arm.loop("arm_rise")
    options = _arm.settings("arm_rise")
    return (
        loop,
        simulate(loop, 1.0, **options, adjoint=FORWARD),
        simulate(loop, 1.0, **options),
        simulate(loop, 1.0, **_arm.solver(rtol=1e-11, atol=1e-11)),
    )


def test_the_forward_loop_agrees_with_diffrax_to_the_solvers_error(arm_short):
    _, forward, diffrax_loop, truth = arm_short
    assert bool(forward.ok)
    # Their step sequences differ in the last digits (rounding decides borderline steps),
    # so their difference is bounded by their own errors, not zero.
    assert abs(int(forward.num_steps) - int(diffrax_loop.num_steps)) <= 5
    for a, b, exact in zip(
        jax.tree.leaves(forward.final_state),
        jax.tree.leaves(diffrax_loop.final_state),
        jax.tree.leaves(truth.final_state),
        strict=True,
    ):
        scale = np.linalg.norm(b - exact) + np.linalg.norm(a - exact) + 1e-12
        assert np.linalg.norm(a - b) <= scale
    np.testing.assert_allclose(forward.sample_ts, diffrax_loop.sample_ts, atol=1e-15)
    np.testing.assert_allclose(
        forward.tracking_error, diffrax_loop.tracking_error, rtol=1e-5, atol=1e-7
    )


def test_the_forward_loop_agrees_with_the_independent_scipy_implementation():
    """Two seconds of the full loop (its stiff start included) against solve_ivp(DOP853)."""
    t_eval = np.linspace(0.0, 2.0, 21)
    theirs = ref.arm_closed_loop(t_eval, controller="rise")
    tight = _arm.solver(solver="tsit5", rtol=1e-10, atol=1e-10)
    traj = simulate(_arm.loop("arm_rise"), 2.0, **tight, output_dt=0.1, adjoint=FORWARD)
    ours = traj.states
    np.testing.assert_allclose(ours.plant.q, theirs["q"], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(ours.plant.dq, theirs["dq"], rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(ours.learner.critic_weights, theirs["Wc"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ours.learner.actor_weights, theirs["Wa"], rtol=1e-5, atol=1e-5)


def test_integrals_of_a_closed_form_loop_are_exact():
    """With resets, x = exp(-r (t - t_k)): int x^2 and int |r x| over each segment."""
    rate, t1 = 2.0, 0.8
    traj = simulate(Decay(rate=rate, reset=True), t1, **EXACT, integrals=True, sample_dt=None)
    segments = np.diff(np.concatenate([[0.0], _decay_events(rate, t1), [t1]]))
    squared = np.sum((1 - np.exp(-2 * rate * segments)) / (2 * rate))
    absolute = np.sum(1 - np.exp(-rate * segments))
    assert float(traj.integrals.squared_tracking_error[0]) == pytest.approx(squared, rel=1e-9)
    assert float(traj.integrals.absolute_plant_input[0]) == pytest.approx(absolute, rel=1e-9)
    assert traj.tracking_error.shape == (0, 1)
    # The RMSE over the run's length, the energy per sampling step.
    rmse = metrics.rmse_of_integral(traj.integrals.squared_tracking_error, t1)
    energy = metrics.energy_of_integral(traj.integrals.absolute_plant_input, 1e-3)
    assert float(rmse) == pytest.approx(np.sqrt(squared / t1), rel=1e-9)
    assert float(energy) == pytest.approx(absolute / 1e-3, rel=1e-9)


def test_the_grid_keeps_only_the_sampled_fields():
    """`sampled` names the fields of the samples the grid keeps: with the plant input alone,
    it is `-r exp(-r t)` on the grid, and the tracking error has no samples."""
    rate = 2.0
    traj = simulate(
        Decay(rate=rate, reset=False), 0.8, **EXACT, sample_dt=0.1, sampled=("plant_input",)
    )
    ts = np.linspace(0.0, 0.8, 9)
    np.testing.assert_allclose(traj.sample_ts, ts, atol=1e-12)
    np.testing.assert_allclose(traj.plant_input[:, 0], -rate * np.exp(-rate * ts), rtol=1e-8)
    assert traj.tracking_error.shape[0] == 0


def test_integrals_take_the_steps_of_the_state_alone(arm_short):
    loop, forward, _, _ = arm_short
    with_integrals = simulate(
        loop, 1.0, **_arm.settings("arm_rise"), adjoint=FORWARD, integrals=True
    )
    assert int(with_integrals.num_steps) == int(forward.num_steps)
    for a, b in zip(
        jax.tree.leaves(with_integrals.final_state),
        jax.tree.leaves(forward.final_state),
        strict=True,
    ):
        # The same steps; the compiled programs differ in their rounding, which this loop's
        # sign chatter amplifies over its 2000 steps (to 1e-9 here), far below its error.
        np.testing.assert_allclose(a, b, rtol=1e-7, atol=1e-12)


def test_the_sampled_metrics_agree_with_their_integral_forms_to_the_samplings_error(arm_short):
    """The sampled RMSE (3.44) and energy (3.45) against their integral forms: a sum over
    samples every `dt` is the integral over `dt` plus half the end values plus a second-order
    remainder (Euler-Maclaurin), so with the end values added back the two agree to a
    remainder that falls fourfold as `dt` halves, and without them (the metrics as defined)
    to the first-order end terms."""
    loop = arm_short[0]
    options = _arm.settings("arm_rise") | {"adjoint": FORWARD, "integrals": True}
    remainders = []
    for dt in (2e-3, 1e-3, 5e-4):
        traj = simulate(loop, 1.0, **options, sample_dt=dt)
        integral = metrics.trajectory_metrics(traj, sample_dt=dt)
        squared = np.sum(np.asarray(traj.tracking_error) ** 2, axis=1)
        absolute = np.sum(np.abs(np.asarray(traj.plant_input)), axis=1)
        # The metrics as defined: within the first-order end terms (a few per mille here).
        assert float(metrics.rmse(traj.tracking_error)) == pytest.approx(
            float(integral["rmse"]), rel=4 * dt
        )
        assert float(metrics.energy(traj.plant_input)) == pytest.approx(
            float(integral["energy"]), rel=dt
        )
        row = []
        for values, total in (
            (squared, np.sum(traj.integrals.squared_tracking_error)),
            (absolute, np.sum(traj.integrals.absolute_plant_input)),
        ):
            row.append(abs(np.sum(values) - total / dt - (values[0] + values[-1]) / 2))
            row[-1] /= np.sum(values)
        remainders.append(row)
    remainders = np.asarray(remainders)
    assert np.all(remainders[:-1] / remainders[1:] > 3.0), remainders


def _reset_loop(phi1: float):
    loop = _arm.loop("arm_rise")
    policy = learning.CovarianceReset(phi0=jnp.asarray(300.0), phi1=jnp.asarray(phi1))
    return eqx.tree_at(lambda l: l.learner.covariance_policy, loop, policy)


def test_a_lockstep_batch_of_resetting_arms_matches_each_alone():
    """Covariance resets in lockstep: each variant's resets are where it resets alone (to
    the solver's error), and its final weights agree with its own run to the solver's
    error."""
    settings = _arm.solver(rtol=1e-9, atol=1e-9) | {"adjoint": FORWARD}
    # Below the initial covariance's smallest eigenvalue (1), so that both reset.
    phis = (0.5, 0.8)
    together = lockstep(_stack([_reset_loop(p) for p in phis]), 0.1, **settings)
    assert bool(jnp.all(together.ok))
    for i, phi in enumerate(phis):
        alone = simulate(_reset_loop(phi), 0.1, **settings)
        count = int(alone.num_events)
        assert count >= 2
        assert int(together.num_events[i]) == count
        np.testing.assert_allclose(
            together.event_times[i, :count], alone.event_times[:count], rtol=1e-6
        )
        np.testing.assert_allclose(
            together.final_state.learner.critic_weights[i],
            alone.final_state.learner.critic_weights,
            rtol=1e-5,
        )


@pytest.mark.parametrize("limit, ok", [(1, False), (2, True)])
def test_a_lane_applies_exactly_max_events_and_fails_on_one_more(limit, ok):
    """Rate 2 crosses twice in 1 s: `max_events = 2` holds both, `max_events = 1` fails at
    the second crossing (alone and in a batch), not after one event too many."""
    alone = simulate(Decay(rate=2.0, reset=True), 1.0, **EXACT, max_events=limit)
    batch = lockstep(_stack([Decay(rate=2.0, reset=True)] * 2), 1.0, **EXACT, max_events=limit)
    assert bool(alone.ok) is ok
    assert [bool(b) for b in batch.ok] == [ok, ok]
    if ok:
        np.testing.assert_allclose(alone.event_times, _decay_events(2.0), rtol=1e-10)
    else:
        assert int(alone.num_events) == 1
        assert float(alone.event_times[0]) == pytest.approx(np.log(2.0) / 2.0, rel=1e-10)


@pytest.mark.parametrize("max_steps, ok", [(9, False), (10, True)])
def test_a_fixed_step_solve_of_n_steps_needs_max_steps_n(max_steps, ok):
    """Ten steps of 0.1 s cover 1 s: `max_steps = 10` is enough, 9 reaches the step limit.
    (No sample grid, and states every 0.5 s: the steps are the solver's alone.)"""
    options = dict(
        stepsize_controller=dfx.ConstantStepSize(), dt0=0.1, adjoint=FORWARD, sample_dt=None,
        output_dt=0.5,
    )  # fmt: skip
    traj = simulate(Decay(rate=1.0, reset=False), 1.0, **options, max_steps=max_steps)
    assert bool(traj.ok) is ok
    assert int(traj.num_steps) == max_steps
    if ok:
        assert float(traj.final_state[0]) == pytest.approx(np.exp(-1.0), rel=1e-6)
    else:
        assert bool(traj.result == dfx.RESULTS.max_steps_reached)
