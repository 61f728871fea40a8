"""`simulate` integrates any `AbstractClosedLoop`: a hand-written one with a closed-form
solution, with and without discrete events."""

import diffrax as dfx
import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import robust_adp as radp
from robust_adp import AbstractClosedLoop, Samples


class Decay(AbstractClosedLoop):
    """`x' = -rate x`, `x(0) = 1`; with `reset`, `x` jumps back to 1 when it falls to 1/2, so
    the events are at `k ln(2) / rate`. Samples: the error `x` and the input `-rate x`."""

    rate: jnp.ndarray = eqx.field(converter=jnp.asarray)
    reset: bool = eqx.field(static=True)

    def init(self):
        return jnp.ones(1)

    def vector_field(self, t, state, args=None):
        return -self.rate * state

    def samples(self, t, state):
        return Samples(
            tracking_error=state, plant_input=-self.rate * state, estimation_error=jnp.zeros(1)
        )

    @property
    def has_events(self):
        return self.reset

    def event_condition(self, state):
        return state[0] - 0.5

    def apply_event(self, state):
        return jnp.ones_like(state)

    def jump_times(self):
        return jnp.zeros((0,))


SETTINGS = dict(stepsize_controller=dfx.PIDController(rtol=1e-10, atol=1e-12))
simulate = eqx.filter_jit(radp.simulate)


def test_simulate_integrates_a_user_loop_to_its_closed_form():
    traj = simulate(Decay(rate=2.0, reset=False), 1.0, **SETTINGS, output_dt=0.25)
    assert bool(traj.ok)
    np.testing.assert_allclose(traj.states[:, 0], np.exp(-2.0 * traj.ts), rtol=1e-9)
    np.testing.assert_allclose(traj.tracking_error[:, 0], np.exp(-2.0 * traj.sample_ts), rtol=1e-9)
    # E_T = sum |tau| = sum 2 exp(-2 t) over the 1 ms samples.
    expected = np.sum(2.0 * np.exp(-2.0 * np.asarray(traj.sample_ts)))
    assert float(radp.metrics.energy(traj.plant_input)) == pytest.approx(expected, rel=1e-9)


def test_events_of_a_user_loop_are_located_and_applied():
    rate = 2.0
    traj = simulate(Decay(rate=rate, reset=True), 1.0, **SETTINGS, output_dt=0.25)
    assert bool(traj.ok)
    count = int(np.floor(rate / np.log(2.0)))
    assert int(traj.num_events) == count
    expected_times = np.arange(1, count + 1) * np.log(2.0) / rate
    np.testing.assert_allclose(traj.event_times[:count], expected_times, rtol=1e-9)
    # Between events x restarts at 1: x(t) = exp(-rate (t - t_k)) after the k-th event.
    last = np.concatenate([[0.0], expected_times])
    t = np.asarray(traj.sample_ts)
    since = t - last[np.searchsorted(last, t, side="right") - 1]
    np.testing.assert_allclose(traj.tracking_error[:, 0], np.exp(-rate * since), rtol=1e-8)
