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

from robust_adp import controllers, plants

from . import _arm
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
    y[:, s["q_ref"]] = rng.uniform(-3.0, 3.0, (COUNT, 2))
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
        reference=y[:, s["q_ref"]],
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
        "q_ref": ours.reference,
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
