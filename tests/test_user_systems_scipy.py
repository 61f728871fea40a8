"""A user's Euler-Lagrange plant of any dimension through the whole robust ADP loop, against
an independent SciPy integration.

A pendulum (`n = 1`) and a planar three-link arm (`n = 3`) are built with
`plants.EulerLagrangeSystem` from plain JAX functions (`C` from `M` by autodiff) and closed
with the sliding variable, RISE or time-varying RISE (the exact `sgn`, as in the thesis), the
online actor-critic on a degree-2 `PolynomialBasis` of `[e1, s]`, a reference, a sinusoidal
disturbance and probing that switches off inside the run. `scipy_reference` writes the
same loop out in NumPy with no autodiff and nothing from `robust_adp` (`C` from the
Christoffel symbols by complex step, the three-link `M` from its kinetic energy and `G` from
its potential), and integrates it with `solve_ivp(DOP853)`.
"""

import dataclasses

import equinox as eqx
import jax
import numpy as np
import pytest

import robust_adp as radp
from robust_adp import (
    controllers,
    disturbances,
    error_systems,
    learning,
    plants,
    probing,
    references,
)

from . import _arm, _user_plants
from . import scipy_reference as ref

T1 = 1.0
OUTPUT_DT = 0.1
T_EVAL = np.linspace(0.0, T1, 11)
T_OFF = 0.55  # the probing switch-off, inside the run
TIGHT = _arm.solver(solver="dopri8", rtol=1e-12, atol=1e-12)

# ---------------------------------------------------------------------------------------------
# The pendulum: M = m l^2, G = m g l sin q, F = b q'; q_ref = a sin(w t) as a function of time.
# ---------------------------------------------------------------------------------------------

PENDULUM = dict(m=1.2, l=0.8, g=9.81, b=0.3)
SINE = dict(a=0.8, w=2.0)
PENDULUM_LEARNER = dict(
    Q=[[10.0, 1.0], [1.0, 2.0]],
    R=[[0.5]],
    kc=20.0,
    normaliser=1.0,
    ka1=0.5,
    ka2=1.0,
    actor_factor=1.0,
    cost_weight=0.5,
    critic_weights0=[1.0, 0.2, 0.5],
    actor_weights0=[0.8, 0.3, 0.4],
    covariance0=[10.0, 10.0, 10.0],
)
PENDULUM_RISE = dict(ks=[15.0], alpha=[3.0], beta=[0.5])
PENDULUM_DISTURBANCE = dict(amplitude=[0.5], frequency=[1.5], phase=[0.3])
PENDULUM_PROBING = dict(amplitude=[[0.4, 0.3]], frequency=[[7.0, 11.0]])
PENDULUM_A1 = [[4.0]]
PENDULUM_Q0, PENDULUM_DQ0 = [0.3], [0.0]


def pendulum_loop() -> radp.ClosedLoop:
    plant = plants.EulerLagrangeSystem(
        dimension=1,
        M=_user_plants.pendulum_mass_matrix,
        G=_user_plants.pendulum_gravity,
        F=_user_plants.viscous_friction,
        parameters=PENDULUM,
    )
    return radp.ClosedLoop(
        plant=plant,
        reference=references.FunctionReference(_user_plants.sine_reference, SINE),
        error_system=error_systems.SlidingVariableErrorSystem(a1=PENDULUM_A1),
        initial=plants.MechanicalState(q=np.array(PENDULUM_Q0), dq=np.array(PENDULUM_DQ0)),
        disturbance=disturbances.SinusoidalDisturbance(**PENDULUM_DISTURBANCE),
        controller=controllers.RISE(**PENDULUM_RISE),
        learner=learning.ActorCritic(
            basis=learning.PolynomialBasis(variables=(0, 1), degree=2),
            Q_on=("e1", "s"),
            **PENDULUM_LEARNER,
        ),
        probing=probing.SumOfSinusoidsProbing(**PENDULUM_PROBING, t_off=T_OFF),
    )


def pendulum_reference() -> ref.EulerLagrangeLoop:
    a, w = SINE["a"], SINE["w"]
    return ref.EulerLagrangeLoop(
        plant=ref.pendulum(PENDULUM["m"], PENDULUM["l"], PENDULUM["g"], PENDULUM["b"]),
        reference=ref.clock(
            lambda t: [a * np.sin(w * t)],
            lambda t: [a * w * np.cos(w * t)],
            lambda t: [-a * w**2 * np.sin(w * t)],
        ),
        a1=np.array(PENDULUM_A1),
        controller=ref.RISE(**PENDULUM_RISE),
        learner=ref.ActorCritic(basis=ref.quadratic_basis(2), **PENDULUM_LEARNER),
        disturbance=ref.Sinusoids(**PENDULUM_DISTURBANCE),
        probing=ref.Probing(**PENDULUM_PROBING, t_off=T_OFF),
        q0=np.array(PENDULUM_Q0),
        dq0=np.array(PENDULUM_DQ0),
    )


# ---------------------------------------------------------------------------------------------
# The three-link arm: point masses at the link ends plus small link inertias, gravity from the
# potential energy; q_ref = z of the exosystem z' = S z rotating about (1, 1, 1).
# ---------------------------------------------------------------------------------------------

ARM3 = dict(m=[1.0, 0.8, 0.5], l=[1.0, 0.7, 0.4], g=9.81, b=[0.2, 0.15, 0.1])
ROTATION = (np.array([[0.0, -1.0, 1.0], [1.0, 0.0, -1.0], [-1.0, 1.0, 0.0]]) / np.sqrt(3)).tolist()
ARM3_REFERENCE = dict(generator=ROTATION, offset=[0.0, 0.0, 0.0], initial=[0.6, 0.0, -0.6])
ARM3_A1 = [[5.0, 1.0, 0.0], [1.0, 4.0, 0.5], [0.0, 0.5, 3.0]]
ARM3_Q = np.diag([20.0, 20.0, 20.0, 2.0, 2.0, 2.0]) + 0.5 * np.eye(6, k=3) + 0.5 * np.eye(6, k=-3)
ARM3_WEIGHTS = np.random.default_rng(0).uniform(0.1, 1.0, (2, 21))
ARM3_LEARNER = dict(
    Q=ARM3_Q.tolist(),
    R=np.diag([0.5, 0.5, 0.5]).tolist(),
    kc=10.0,
    normaliser=1.0,
    ka1=0.2,
    ka2=1.0,
    actor_factor=1.0,
    cost_weight=0.5,
    critic_weights0=ARM3_WEIGHTS[0].tolist(),
    actor_weights0=ARM3_WEIGHTS[1].tolist(),
    covariance0=[5.0] * 21,
)
ARM3_CONTROLLERS = {
    "rise": dict(ks=[30.0, 20.0, 10.0], alpha=[3.0, 3.0, 3.0], beta=[1.0, 1.0, 1.0]),
    "tv_rise": dict(
        ks0=[30.0, 20.0, 10.0],
        gamma1=0.96,
        delta1=0.05,
        alpha0=[3.0, 3.0, 3.0],
        gamma2=1.6,
        delta2=0.2,
        beta=[1.0, 1.0, 1.0],
    ),
}
ARM3_DISTURBANCE = dict(amplitude=[1.0, 0.6, 0.3], frequency=[1.0, 2.0, 3.0], phase=[0.0, 1.0, 2.0])
ARM3_PROBING = dict(
    amplitude=[[1.0, 0.5], [0.8, 0.4], [0.5, 0.3]],
    frequency=[[7.0, 13.0], [9.0, 17.0], [11.0, 19.0]],
)
ARM3_Q0, ARM3_DQ0 = [0.4, 0.2, -0.3], [0.0, 0.3, 0.0]


def three_link_loop(controller: str) -> radp.ClosedLoop:
    plant = plants.EulerLagrangeSystem(
        dimension=3,
        M=_user_plants.three_link_mass_matrix,
        G=_user_plants.three_link_gravity,
        F=_user_plants.viscous_friction,
        parameters=ARM3,
    )
    kind = controllers.RISE if controller == "rise" else controllers.TimeVaryingRISE
    return radp.ClosedLoop(
        plant=plant,
        reference=references.LinearExosystem(**ARM3_REFERENCE),
        error_system=error_systems.SlidingVariableErrorSystem(a1=ARM3_A1),
        initial=plants.MechanicalState(q=np.array(ARM3_Q0), dq=np.array(ARM3_DQ0)),
        disturbance=disturbances.SinusoidalDisturbance(**ARM3_DISTURBANCE),
        controller=kind(**ARM3_CONTROLLERS[controller]),
        learner=learning.ActorCritic(
            basis=learning.PolynomialBasis(variables=tuple(range(6)), degree=2),
            Q_on=("e1", "s"),
            **ARM3_LEARNER,
        ),
        probing=probing.SumOfSinusoidsProbing(**ARM3_PROBING, t_off=T_OFF),
    )


def three_link_reference(controller: str) -> ref.EulerLagrangeLoop:
    kind = ref.RISE if controller == "rise" else ref.TimeVaryingRISE
    return ref.EulerLagrangeLoop(
        plant=ref.three_link_arm(ARM3["m"], ARM3["l"], ARM3["g"], ARM3["b"]),
        reference=ref.exosystem(**ARM3_REFERENCE),
        a1=np.array(ARM3_A1),
        controller=kind(**ARM3_CONTROLLERS[controller]),
        learner=ref.ActorCritic(basis=ref.quadratic_basis(6), **ARM3_LEARNER),
        disturbance=ref.Sinusoids(**ARM3_DISTURBANCE),
        probing=ref.Probing(**ARM3_PROBING, t_off=T_OFF),
        q0=np.array(ARM3_Q0),
        dq0=np.array(ARM3_DQ0),
    )


simulate = eqx.filter_jit(radp.simulate)


@eqx.filter_jit
def vector_fields(loop: radp.ClosedLoop, ts, states: radp.ClosedLoopState):
    # Compiled: op by op the three-link arm's autodiff Coriolis costs four times longer.
    return jax.vmap(loop.vector_field)(ts, states)


def simulated_states(loop: radp.ClosedLoop) -> radp.ClosedLoopState:
    traj = simulate(loop, T1, **TIGHT, output_dt=OUTPUT_DT)
    assert bool(traj.ok)
    return traj.states


LOOPS = {
    "pendulum": (pendulum_loop, pendulum_reference),
    "three_link_rise": (lambda: three_link_loop("rise"), lambda: three_link_reference("rise")),
    "three_link_tv_rise": (
        lambda: three_link_loop("tv_rise"),
        lambda: three_link_reference("tv_rise"),
    ),
}


def _our_state(loop: radp.ClosedLoop, theirs: ref.EulerLagrangeLoop, y, s0) -> radp.ClosedLoopState:
    """The reference's state vectors `y` (rows) as the package's batched state."""
    sl = theirs.slices()
    size = sl["Wc"].stop - sl["Wc"].start
    controller = eqx.tree_at(
        lambda c: (c.rho, c.feedback0), loop.init().controller, (y[:, sl["rho"]], s0)
    )
    if isinstance(controller, controllers.TimeVaryingRISEState):
        controller = eqx.tree_at(lambda c: c.feedback_integral, controller, y[:, sl["sint"]])
    return radp.ClosedLoopState(
        plant=plants.MechanicalState(q=y[:, sl["q"]], dq=y[:, sl["dq"]]),
        reference=y[:, sl["z"]],
        controller=controller,
        learner=learning.ActorCriticState(
            critic_weights=y[:, sl["Wc"]],
            actor_weights=y[:, sl["Wa"]],
            covariance=y[:, sl["lam"]].reshape(-1, size, size),
        ),
        observer=None,
    )


def _random_states(theirs: ref.EulerLagrangeLoop, count: int, seed: int):
    """States where no term vanishes: `Wc != Wa`, a full covariance, `rho`, `s(0)` and the
    integral of `s` non-zero (on both sides of time-varying RISE's `delta2`)."""
    rng = np.random.default_rng(seed)
    sl, n = theirs.slices(), theirs.plant.dimension
    size = sl["Wc"].stop - sl["Wc"].start
    y = np.zeros((count, sl["lam"].stop))
    y[:, sl["q"]] = rng.uniform(-np.pi, np.pi, (count, n))
    y[:, sl["dq"]] = rng.normal(scale=2.0, size=(count, n))
    y[:, sl["z"]] = rng.uniform(-1.0, 1.0, (count, sl["z"].stop - sl["z"].start))
    y[:, sl["rho"]] = rng.normal(scale=10.0, size=(count, n))
    y[:, sl["sint"]] = rng.normal(scale=0.3, size=(count, n))
    y[:, sl["Wc"]] = rng.normal(size=(count, size))
    y[:, sl["Wa"]] = rng.normal(size=(count, size))
    a = rng.normal(size=(count, size, size))
    y[:, sl["lam"]] = (a @ np.swapaxes(a, 1, 2) / size + 0.5 * np.eye(size)).reshape(count, -1)
    return y, rng.normal(size=(count, n))


def _gap(ours, theirs) -> float:
    """The largest difference relative to the largest entry of the reference."""
    return float(np.max(np.abs(np.asarray(ours) - theirs)) / np.max(np.abs(theirs)))


def _named(state: radp.ClosedLoopState) -> dict:
    """A (batched) package state by the reference's names."""
    out = {
        "q": state.plant.q,
        "dq": state.plant.dq,
        "z": state.reference,
        "rho": state.controller.rho,
        "Wc": state.learner.critic_weights,
        "Wa": state.learner.actor_weights,
        "lam": state.learner.covariance.reshape(state.learner.covariance.shape[0], -1),
    }
    if isinstance(state.controller, controllers.TimeVaryingRISEState):
        out["sint"] = state.controller.feedback_integral
    return out


@pytest.mark.parametrize("name", list(LOOPS))
def test_vector_field_matches_the_reference_at_random_states(name):
    """Every law at once, away from the simulated trajectories, before and after the probing
    switch-off. Measured: agreement to 5e-15 of each derivative's largest entry. The
    three-link reference with `C = 0` differs in `q''` by 3e-4 to 3e-3 of it (the large RISE
    torques at these states dominate), so the comparison sees the Christoffel `C`."""
    make_loop, make_reference = LOOPS[name]
    loop, theirs = make_loop(), make_reference()
    ts = np.array([0.0, 0.13, 0.37, T_OFF - 1e-3, T_OFF, 0.8])
    y, s0 = _random_states(theirs, len(ts), seed=len(name))
    ours = _named(vector_fields(loop, ts, _our_state(loop, theirs, y, s0)))
    expected = np.stack(
        [theirs.vector_field(t, yi, si) for t, yi, si in zip(ts, y, s0, strict=True)]
    )
    sl = theirs.slices()
    for key, value in ours.items():
        assert _gap(value, expected[:, sl[key]]) < 1e-12, key
    if theirs.plant.dimension > 1:
        zero_c = dataclasses.replace(
            theirs, plant=dataclasses.replace(theirs.plant, coriolis=lambda q, dq: np.zeros((3, 3)))
        )
        wrong = np.stack(
            [zero_c.vector_field(t, yi, si) for t, yi, si in zip(ts, y, s0, strict=True)]
        )
        assert _gap(ours["dq"], wrong[:, sl["dq"]]) > 1e-5


# The 3-link trajectories take 10-20 s each: they run in the slow selection that CI runs.
_TRAJECTORY_CASES = [
    name if name == "pendulum" else pytest.param(name, marks=[pytest.mark.slow, pytest.mark.ci])
    for name in LOOPS
]


@pytest.mark.parametrize("name", _TRAJECTORY_CASES)
def test_closed_loop_agrees_with_the_scipy_integration(name):
    """One second of the whole loop, the initial transient and the probing switch-off included:
    `simulate` (Dopri8, rtol = atol = 1e-12) against `solve_ivp(DOP853)` at 1e-11, every
    0.1 s, in the plant states, the reference, the RISE integral (and the integral of `s`),
    the critic and actor weights and the covariance, each relative to its largest entry.

    The bound 1e-7 is about eight times the reference's own error. Measured agreement: 2e-10
    (pendulum), 1.3e-8 (three-link RISE, in `q'`) and 3.4e-10 (time-varying RISE). Tightening
    the reference to 1e-12 moves it by 1.7e-11, 1.3e-8 and 4.5e-10: the three-link RISE gap is
    the reference's error at 1e-11 (its exact `sgn(s)` crosses zero four times), and against
    the reference at 1e-12 the package agrees to 2e-10 there. The weights move by 0.07 to 0.35
    in the second; a reference with `C = 0` is 1e-3 to 1e-2 away from the three-link runs.
    """
    make_loop, make_reference = LOOPS[name]
    loop, theirs = make_loop(), make_reference()
    expected = ref.simulate(theirs, T_EVAL, rtol=1e-11, atol=1e-11)
    got = simulated_states(loop)
    for key, value in _named(got).items():
        assert _gap(value, np.reshape(expected[key], np.shape(value))) < 1e-7, key
    np.testing.assert_allclose(got.controller.feedback0[0], expected["s0"], rtol=1e-14)
    # The learning moves the weights by far more than the tolerance.
    for key in ("Wc", "Wa"):
        assert np.max(np.abs(expected[key][-1] - expected[key][0])) > 1e-2
