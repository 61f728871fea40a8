"""The composed closed loops' right-hand sides against the independent SciPy implementation,
at random states: every law at once, away from the trajectories the simulations visit.

The states are drawn so that no update term vanishes: the critic and actor weights differ
(at `Wc = Wa` the actor's update has no `Wa - Wc` term), the covariance is a full symmetric
positive-definite matrix (a diagonal one hides a transposed product), the RISE integrals and
the initial sliding variable are not zero, and times fall on both sides of the probing
switch-off. `scipy_reference` writes every formula out by hand, with no autodiff.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import robust_adp as radp
from robust_adp import controllers, plants

from . import _arm, _nondegenerate
from . import scipy_reference as ref
from .test_vessel import loop as vessel_loop

COUNT = 12
# Before the probing switch-off at 25 s, at it (probing is off from t_off on) and after it.
TIMES = np.array([0.0, 0.37, 3.1, 9.7, 17.2, 24.9, 24.999, 25.0, 25.001, 28.4, 31.3, 34.9])


def vector_fields(loop, ts, states):
    # Op by op: a dozen states cost less than compiling the vector field.
    return jax.vmap(loop.vector_field)(ts, states)


def _assert_matches(ours, theirs, slices):
    """Each derivative of ours against the reference's entries, relative to their size."""
    for key, value in ours.items():
        expected = theirs[:, slices[key]]
        scale = np.max(np.abs(expected))
        assert scale > 0, key
        np.testing.assert_allclose(value, expected, rtol=1e-10, atol=1e-11 * scale, err_msg=key)


def _spd(rng, n, count):
    a = rng.normal(size=(count, n, n))
    return a @ np.swapaxes(a, 1, 2) / n + 0.5 * np.eye(n)


def _arm_states(seed):
    """Random reference-layout arm states `(COUNT, 90)` and initial sliding variables."""
    rng = np.random.default_rng(seed)
    s = ref.ARM_SLICES
    y = np.zeros((COUNT, ref.ARM_NSTATE))
    y[:, s["q"]] = rng.uniform(-np.pi, np.pi, (COUNT, 2))
    y[:, s["dq"]] = rng.normal(scale=2.0, size=(COUNT, 2))
    y[:, s["z"]] = rng.uniform(-3.0, 3.0, (COUNT, 2))
    y[:, s["rho"]] = rng.normal(scale=30.0, size=(COUNT, 2))
    # Both sides of alpha's threshold delta2 = 2.81.
    y[:, s["sint"]] = rng.normal(scale=3.0, size=(COUNT, 2))
    y[:, s["Wc"]] = rng.normal(size=(COUNT, 8))
    y[:, s["Wa"]] = rng.normal(size=(COUNT, 8))
    y[:, s["lam"]] = _spd(rng, 8, COUNT).reshape(COUNT, 64)
    s0 = rng.normal(scale=5.0, size=(COUNT, 2))
    return y, s0


def _our_arm_states(loop, y, s0):
    s = ref.ARM_SLICES
    template = loop.init()
    controller = template.controller
    controller = eqx.tree_at(lambda c: (c.rho, c.feedback0), controller, (y[:, s["rho"]], s0))
    if isinstance(controller, controllers.TimeVaryingRISEState):
        controller = eqx.tree_at(lambda c: c.feedback_integral, controller, y[:, s["sint"]])
    learner = type(template.learner)(
        critic_weights=y[:, s["Wc"]],
        actor_weights=y[:, s["Wa"]],
        covariance=y[:, s["lam"]].reshape(-1, 8, 8),
    )
    return type(template)(
        plant=plants.MechanicalState(q=y[:, s["q"]], dq=y[:, s["dq"]]),
        reference=y[:, s["z"]],
        controller=controller,
        learner=learner,
        observer=None,
    )


NON_SYMMETRIC_A1 = [[15.6, 12.0], [9.0, 10.4]]

ARM_CASES = [
    ("arm_rise", (), {"controller": "rise"}),
    ("arm_tv_rise", (), {"controller": "tv_rise"}),
    (
        "arm_tv_rise_printed",
        (),
        {"controller": "tv_rise", "a1_22": 10.6, "actor_factor": 0.5, "alpha_argument": "s"},
    ),
    (
        "arm_rise",
        (f"error_system.a1={NON_SYMMETRIC_A1}", "controller.subtract_initial=false"),
        {"controller": "rise", "a1": NON_SYMMETRIC_A1, "subtract_initial": False},
    ),
    (
        "arm_tv_rise",
        (f"error_system.a1={NON_SYMMETRIC_A1}",),
        {"controller": "tv_rise", "a1": NON_SYMMETRIC_A1},
    ),
]


@pytest.mark.parametrize(
    "name, overrides, options",
    ARM_CASES,
    ids=["rise", "tv_rise", "tv_rise_printed", "rise_nonsymmetric_a1", "tv_rise_nonsymmetric_a1"],
)
def test_arm_vector_field_matches_the_reference_at_random_states(name, overrides, options):
    loop = _arm.loop(name, *overrides)
    y, s0 = _arm_states(seed=len(overrides) + 7 * len(options))
    ours = vector_fields(loop, TIMES, _our_arm_states(loop, y, s0))
    theirs = np.stack(
        [ref.arm_vector_field(t, yi, si, **options) for t, yi, si in zip(TIMES, y, s0, strict=True)]
    )
    s = ref.ARM_SLICES
    pairs = {
        "q": ours.plant.q,
        "dq": ours.plant.dq,
        "z": ours.reference,
        "rho": ours.controller.rho,
        "Wc": ours.learner.critic_weights,
        "Wa": ours.learner.actor_weights,
        "lam": ours.learner.covariance.reshape(COUNT, 64),
    }
    if options["controller"] == "tv_rise":
        pairs["sint"] = ours.controller.feedback_integral
    _assert_matches(pairs, theirs, s)
    # s(0) is a constant of the loop.
    np.testing.assert_array_equal(ours.controller.feedback0, 0.0)


def _vessel_states(seed):
    rng = np.random.default_rng(seed)
    s = ref.VESSEL_SLICES
    y = np.zeros((COUNT, ref.VESSEL_NSTATE))
    y[:, s["eta"]] = rng.normal(scale=[5.0, 5.0, 1.0], size=(COUNT, 3))
    y[:, s["nu"]] = rng.normal(scale=2.0, size=(COUNT, 3))
    y[:, s["eta_d"]] = rng.normal(scale=[8.0, 8.0, 2.0], size=(COUNT, 3))
    y[:, s["Wc"]] = rng.normal(size=(COUNT, 12))
    y[:, s["Wa"]] = rng.normal(size=(COUNT, 12))
    y[:, s["lam"]] = (20 * _spd(rng, 12, COUNT)).reshape(COUNT, 144)
    y[:, s["y"]] = rng.normal(scale=100.0, size=(COUNT, 3))
    return y


@pytest.mark.parametrize("name, ndo", [("vessel_no_ndo", False), ("vessel_ndo", True)])
def test_vessel_vector_field_matches_the_reference_at_random_states(name, ndo):
    loop = vessel_loop(name)
    y = _vessel_states(seed=int(ndo))
    s = ref.VESSEL_SLICES
    template = loop.init()
    states = type(template)(
        plant=type(template.plant)(eta=y[:, s["eta"]], nu=y[:, s["nu"]]),
        reference=y[:, s["eta_d"]],
        controller=None,
        learner=type(template.learner)(
            critic_weights=y[:, s["Wc"]],
            actor_weights=y[:, s["Wa"]],
            covariance=y[:, s["lam"]].reshape(-1, 12, 12),
        ),
        observer=type(template.observer)(y=y[:, s["y"]]) if ndo else None,
    )
    ours = vector_fields(loop, TIMES, states)
    theirs = np.stack(
        [ref.vessel_vector_field(t, yi, ndo=ndo) for t, yi in zip(TIMES, y, strict=True)]
    )
    pairs = {
        "eta": ours.plant.eta,
        "nu": ours.plant.nu,
        "eta_d": ours.reference,
        "Wc": ours.learner.critic_weights,
        "Wa": ours.learner.actor_weights,
        "lam": ours.learner.covariance.reshape(COUNT, 144),
    }
    if ndo:
        pairs["y"] = ours.observer.y
    _assert_matches(pairs, theirs, s)


@pytest.mark.parametrize("overrides", [(), (f"error_system.a1={NON_SYMMETRIC_A1}",)])
def test_arm_lumped_uncertainty_closes_the_sliding_dynamics(overrides):
    """`f + d = M s' + C s + tau` (3.5)-(3.6) at random states, with `s'` from the plant's
    own acceleration: `s' = q_ref'' - q'' + a1 (q_ref' - q')`."""
    loop = _arm.loop("arm_rise", *overrides)
    y, s0 = _arm_states(seed=3)
    states = _our_arm_states(loop, y, s0)
    derivative = vector_fields(loop, TIMES, states)
    signals = jax.vmap(loop.signals)(jnp.asarray(TIMES), states)
    zeta = ref.ARM_DEFAULTS["zeta"]
    a1 = np.asarray(loop.error_system.a1)
    for i in range(COUNT):
        q, dq = np.asarray(states.plant.q[i]), np.asarray(states.plant.dq[i])
        q_ref = np.asarray(states.reference[i])
        dq_ref, ddq_ref = ref.S_REF @ q_ref, ref.S_REF @ ref.S_REF @ q_ref
        s = dq_ref - dq + a1 @ (q_ref - q)
        ds = ddq_ref - np.asarray(derivative.plant.dq[i]) + a1 @ (dq_ref - dq)
        expected = (
            ref.arm_M(q, zeta) @ ds
            + ref.arm_C(q, dq, zeta) @ s
            + np.asarray(signals.plant_input[i])
        )
        np.testing.assert_allclose(signals.lumped_uncertainty[i], expected, rtol=1e-9, atol=1e-9)


# --- A model that is not the plant; an observer whose G_d is not G_u ---------------------------

MODEL_ZETA = ref.ARM_DEFAULTS["zeta"]
PLANT_ZETA = _nondegenerate.PLANT_ZETA


def _mismatched(name: str, *overrides: str) -> radp.ClosedLoop:
    """The config's loop with its true plant replaced (`PLANT_ZETA`), its model kept."""
    loop = _arm.loop(name, *overrides)
    assert tuple(np.asarray(loop.model.zeta)) == tuple(MODEL_ZETA)
    return eqx.tree_at(lambda l: l.plant, loop, plants.TwoLinkArm(zeta=PLANT_ZETA))


def test_the_learner_and_error_system_see_the_model_and_the_plant_moves_as_itself():
    """With `model != plant`, `A(X)`, `B(X)` (3.12)-(3.13), hence the actor, critic and
    covariance rates, are the reference's at the model's `zeta`; the plant's acceleration is
    `M^-1 (tau - C q' - G - d)` at the plant's; the lumped uncertainty `f + d` closes the
    sliding dynamics of the true plant (3.5)-(3.6)."""
    loop = _mismatched("arm_rise")
    y, s0 = _arm_states(seed=41)
    states = _our_arm_states(loop, y, s0)
    ours = vector_fields(loop, TIMES, states)
    theirs = np.stack(
        [
            ref.arm_vector_field(t, yi, si, controller="rise", zeta=MODEL_ZETA)
            for t, yi, si in zip(TIMES, y, s0, strict=True)
        ]
    )
    pairs = {
        "q": ours.plant.q,
        "z": ours.reference,
        "rho": ours.controller.rho,
        "Wc": ours.learner.critic_weights,
        "Wa": ours.learner.actor_weights,
        "lam": ours.learner.covariance.reshape(COUNT, 64),
    }
    _assert_matches(pairs, theirs, ref.ARM_SLICES)
    signals = jax.vmap(loop.signals)(jnp.asarray(TIMES), states)
    a1 = np.asarray(loop.error_system.a1)
    reference = ref.arm_loop(controller="rise", zeta=MODEL_ZETA)
    for i, (t, yi, si) in enumerate(zip(TIMES, y, s0, strict=True)):
        tau = reference.signals(t, yi, si)["tau"]
        np.testing.assert_allclose(signals.plant_input[i], tau, rtol=1e-10, atol=1e-9)
        q, dq, q_ref = (
            yi[ref.ARM_SLICES["q"]],
            yi[ref.ARM_SLICES["dq"]],
            yi[ref.ARM_SLICES["z"]],
        )
        d = 50.0 * np.array([np.sin(t), np.cos(t)])
        ddq = np.linalg.solve(
            ref.arm_M(q, PLANT_ZETA),
            tau - ref.arm_C(q, dq, PLANT_ZETA) @ dq - ref.arm_G(q, PLANT_ZETA) - d,
        )
        np.testing.assert_allclose(ours.plant.dq[i], ddq, rtol=1e-9, atol=1e-9)
        dq_ref, ddq_ref = ref.S_REF @ q_ref, ref.S_REF @ ref.S_REF @ q_ref
        s = dq_ref - dq + a1 @ (q_ref - q)
        ds = ddq_ref - ddq + a1 @ (dq_ref - dq)
        lumped = ref.arm_M(q, PLANT_ZETA) @ ds + ref.arm_C(q, dq, PLANT_ZETA) @ s + tau
        np.testing.assert_allclose(signals.lumped_uncertainty[i], lumped, rtol=1e-9, atol=1e-8)


def test_a_model_based_controller_is_handed_the_model():
    """Computed torque in a loop whose model is not its plant: its term is
    `M(q) (q_ref'' + kd e' + kp e) + C(q, q') q' + G(q)` with the model's matrices."""
    loop = _mismatched("arm_computed_torque", "controller.kp=[900.0, 400.0]")
    rng = np.random.default_rng(43)
    template = loop.init()
    q, dq = rng.uniform(-np.pi, np.pi, (COUNT, 2)), rng.normal(scale=2.0, size=(COUNT, 2))
    q_ref = rng.uniform(-3.0, 3.0, (COUNT, 2))
    states = type(template)(
        plant=plants.MechanicalState(q=q, dq=dq),
        reference=q_ref,
        controller=None,
        learner=None,
        observer=None,
    )
    terms = jax.vmap(loop.signals)(jnp.asarray(TIMES), states).robust_term
    kp, kd = np.array([900.0, 400.0]), np.array([60.0, 60.0])
    for i in range(COUNT):
        dq_ref, ddq_ref = ref.S_REF @ q_ref[i], ref.S_REF @ ref.S_REF @ q_ref[i]
        acceleration = ddq_ref + kd * (dq_ref - dq[i]) + kp * (q_ref[i] - q[i])
        expected = (
            ref.arm_M(q[i], MODEL_ZETA) @ acceleration
            + ref.arm_C(q[i], dq[i], MODEL_ZETA) @ dq[i]
            + ref.arm_G(q[i], MODEL_ZETA)
        )
        np.testing.assert_allclose(terms[i], expected, rtol=1e-11, atol=1e-9)


def _disturbance_input_loop() -> radp.ClosedLoop:
    """`x' = A x + B u + E d` (E unlike B), regulated with `G_d = E`, a nonlinear
    disturbance observer `P = scale L x` with `L` 2 x 3 and dense, a two-channel sinusoidal
    disturbance, probing on both input channels and an actor-critic."""
    nd = _nondegenerate
    plant = nd.DisturbanceInputPlant(nd.PLANT_A, nd.PLANT_B, nd.PLANT_E)
    gain = radp.observers.LinearObserverGain(scale=4.0, matrix=nd.asymmetric(2, 3, seed=31))
    learner = radp.learning.ActorCritic(
        basis=radp.learning.QuadraticBasis(3),
        Q=jnp.eye(3),
        R=jnp.eye(2),
        kc=1.0,
        normaliser=1.0,
        ka1=0.5,
        ka2=0.1,
        actor_factor=1.0,
        cost_weight=0.5,
        critic_weights0=jnp.linspace(0.2, 1.0, 6),
        actor_weights0=jnp.linspace(-0.5, 0.7, 6),
        covariance0=jnp.eye(6),
    )
    return radp.ClosedLoop(
        plant=plant,
        reference=radp.references.LinearExosystem(jnp.zeros((0, 0)), jnp.zeros(0), jnp.zeros(0)),
        error_system=nd.DisturbanceInputRegulation(),
        initial=jnp.array([0.4, -1.2, 0.9]),
        disturbance=radp.disturbances.SinusoidalDisturbance(
            amplitude=[1.5, -0.8], frequency=[2.0, 0.7], phase=[0.3, 1.1]
        ),
        learner=learner,
        observer=radp.observers.NonlinearDisturbanceObserver(gain, initial_estimate=[0.2, -0.1]),
        probing=radp.probing.SumOfSinusoidsProbing(
            amplitude=[[0.7], [0.4]], frequency=[[3.0], [5.0]], t_off=30.0
        ),
    )


def test_an_observer_with_g_d_unlike_g_u_estimates_the_disturbance_at_its_gain_rate():
    """At random states of the loop: the uncertainty the observer's model leaves unexplained
    is the disturbance `d` itself (its own channel `E`), the metric samples' estimation error
    is `d - Delta_hat`, and the estimate moves as `Delta_hat' = H (d - Delta_hat)` with
    `H = dP/dX E` (Theorem 2.2), which holds only if the observer is told every input the
    plant receives and uses `G_d` where it should."""
    loop = _disturbance_input_loop()
    rng = np.random.default_rng(47)
    template = loop.init()
    gain = np.asarray(loop.observer.gain.jacobian(template.plant)) @ _nondegenerate.PLANT_E
    ts = TIMES[:6]
    states = eqx.tree_at(
        lambda s: (s.plant, s.observer.y, s.learner.critic_weights),
        jax.tree.map(lambda x: jnp.stack([x] * len(ts)), template),
        tuple(jnp.asarray(rng.normal(size=(len(ts), k))) for k in (3, 2, 6)),
    )

    def estimate_of(s):
        errors = loop.error_system(loop.model, s.plant, loop.reference, s.reference)
        return loop.observer.estimate(errors, s.observer)

    def at(t, state):
        rate = jax.jvp(estimate_of, (state,), (loop.vector_field(t, state),))[1]
        error = loop.samples(t, state).estimation_error
        return loop.observed_uncertainty(t, state), estimate_of(state), error, rate

    observed, estimate, error, rate = eqx.filter_jit(jax.vmap(at))(jnp.asarray(ts), states)
    d = np.stack([1.5 * np.sin(2.0 * ts + 0.3), -0.8 * np.sin(0.7 * ts + 1.1)], axis=1)
    np.testing.assert_allclose(observed, d, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(error, d - estimate, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(rate, (d - estimate) @ gain.T, rtol=1e-11, atol=1e-11)
