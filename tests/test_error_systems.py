"""Error systems: the sliding variable (3.3), (3.11)-(3.13), the vessel's kinematic law and
feed-forward (4.6)-(4.16), and regulation (2.18), against closed forms written out in NumPy.

The values break the special cases: `a1` is not symmetric (a transposed `a1` changes `s`), the
vessel's gain `b_eta` differs per axis and its heading is not zero (a transposed rotation
changes `nu_d`), `q != q'`, the reference is an exosystem with a non-symmetric generator and
an offset or a function of time at `t != 0` (its state then has one entry, not `n`), the
control-affine plant's `g(x)` is 3 x 2 and depends on `x`, and the model is not the plant.
`M`, `C`, `G` and the vessel's `f(nu)` come from ``scipy_reference``.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from robust_adp import error_systems, plants, references

from . import scipy_reference as ref

# --- The sliding variable around the two-link arm ---------------------------------------------

A1 = np.array([[15.6, 12.0], [9.0, 10.4]])  # not symmetric; eigenvalues 23.7 and 2.3
MODEL_ZETA = (5.6, 1.3, 0.8, 1.5, 9.81)
PLANT_ZETA = (5.0, 1.0, 1.0, 1.2, 9.81)
FRICTION = np.array([0.4, 0.9])
ARM_STATE = plants.MechanicalState(q=jnp.array([0.7, -1.3]), dq=jnp.array([2.1, 0.4]))
SLIDING = error_systems.SlidingVariableErrorSystem(a1=A1)
ARM_MODEL = plants.TwoLinkArm(zeta=MODEL_ZETA)
ARM_PLANT = plants.TwoLinkArm(zeta=PLANT_ZETA, viscous_friction=FRICTION)

EXO_S = np.array([[0.2, 1.3], [-0.9, -0.1]])
EXO_C = np.array([0.5, -0.3])
WAVE_A = 0.8
T = 1.7


def wave(t, p):
    return jnp.array([p["a"] * jnp.sin(2.0 * t) + 0.4, -1.1 * jnp.cos(0.7 * t) + 0.3 * t])


def wave_numpy(t):
    """Position, velocity and acceleration of `wave` by hand."""
    a = WAVE_A
    return (
        np.array([a * np.sin(2 * t) + 0.4, -1.1 * np.cos(0.7 * t) + 0.3 * t]),
        np.array([2 * a * np.cos(2 * t), 0.77 * np.sin(0.7 * t) + 0.3]),
        np.array([-4 * a * np.sin(2 * t), 0.539 * np.cos(0.7 * t)]),
    )


def exosystem_numpy(z):
    velocity = EXO_S @ z + EXO_C
    return z, velocity, EXO_S @ velocity


ARM_REFERENCES = {
    # (reference, its state, position/velocity/acceleration by hand, z' by hand)
    "exosystem": (
        references.LinearExosystem(generator=EXO_S, offset=EXO_C, initial=[0.0, 0.0]),
        np.array([0.8, -1.6]),
        exosystem_numpy,
        lambda z: EXO_S @ z + EXO_C,
    ),
    "function": (
        references.FunctionReference(wave, {"a": WAVE_A}, t0=T),
        np.array([T]),
        lambda z: wave_numpy(z[0]),
        lambda z: np.ones(1),
    ),
}


def sliding_expected(reference_name: str) -> dict:
    """(3.3), (3.11)-(3.13) by hand with the model's `M`, `C`."""
    _, z, signals, field = ARM_REFERENCES[reference_name]
    q, dq = np.asarray(ARM_STATE.q), np.asarray(ARM_STATE.dq)
    q_ref, dq_ref, _ = signals(z)
    e1 = q_ref - q
    s = (dq_ref - dq) + A1 @ e1
    m_inv = np.linalg.inv(ref.arm_M(q, MODEL_ZETA))
    c = ref.arm_C(q, dq, MODEL_ZETA)
    nz = len(z)
    b = np.concatenate([np.zeros((2, 2)), m_inv, np.zeros((nz, 2))])
    return dict(
        state=np.concatenate([e1, s, z]),
        drift=np.concatenate([-A1 @ e1 + s, -m_inv @ (c @ s), field(z)]),
        input_matrix=b,
        disturbance_matrix=b,
        tracking_error=e1,
        feedback=s,
        feedforward=np.zeros(2),
        input_map=-np.eye(2),
    )


@pytest.mark.parametrize("reference_name", list(ARM_REFERENCES))
def test_the_sliding_variable_signals_are_3_3_and_3_12(reference_name):
    reference, z, _, _ = ARM_REFERENCES[reference_name]
    signals = SLIDING(ARM_MODEL, ARM_STATE, reference, jnp.asarray(z))
    for name, value in sliding_expected(reference_name).items():
        np.testing.assert_allclose(
            getattr(signals, name), value, rtol=1e-13, atol=1e-13, err_msg=name
        )
    nz = len(z)
    assert signals.state_blocks == (("e1", 0, 2), ("s", 2, 4), ("q_ref", 4, 4 + nz))


@pytest.mark.parametrize("reference_name", list(ARM_REFERENCES))
def test_the_lumped_uncertainty_is_3_6_with_the_true_plant(reference_name):
    """`f + d` with `f = M (q_ref'' + a1 e1') + C (q_ref' + a1 e1) + G + F` (3.6) from the
    plant (not the model), and it closes the sliding dynamics `f + d = M s' + C s + tau` for
    any `tau`, with `s'` from the plant's own acceleration."""
    reference, z, signals, _ = ARM_REFERENCES[reference_name]
    d = np.array([1.7, -2.9])
    lumped = SLIDING.lumped_uncertainty(ARM_PLANT, ARM_STATE, reference, jnp.asarray(z), d)
    q, dq = np.asarray(ARM_STATE.q), np.asarray(ARM_STATE.dq)
    q_ref, dq_ref, ddq_ref = signals(z)
    e1, de1 = q_ref - q, dq_ref - dq
    mass, coriolis = ref.arm_M(q, PLANT_ZETA), ref.arm_C(q, dq, PLANT_ZETA)
    gravity, friction = ref.arm_G(q, PLANT_ZETA), FRICTION * dq
    f = mass @ (ddq_ref + A1 @ de1) + coriolis @ (dq_ref + A1 @ e1) + gravity + friction
    np.testing.assert_allclose(lumped, f + d, rtol=1e-13, atol=1e-12)

    tau = np.array([-3.2, 5.5])
    ddq = np.linalg.solve(mass, tau - coriolis @ dq - gravity - friction - d)
    s, ds = de1 + A1 @ e1, ddq_ref - ddq + A1 @ de1
    np.testing.assert_allclose(lumped, mass @ ds + coriolis @ s + tau, rtol=1e-12, atol=1e-11)


@pytest.mark.parametrize("reference_name", list(ARM_REFERENCES))
def test_the_sliding_variable_model_moves_as_the_plant_does(reference_name):
    """Where the model is the plant: with the plant input `feedforward + input_map u`, the
    augmented state moves as `X' = A + B (u + f + d)`, `X' = [e1', s', z']` from the plant's
    acceleration."""
    reference, z, signals, field = ARM_REFERENCES[reference_name]
    d, u = np.array([1.7, -2.9]), np.array([4.1, -0.6])
    sig = SLIDING(ARM_PLANT, ARM_STATE, reference, jnp.asarray(z))
    lumped = SLIDING.lumped_uncertainty(ARM_PLANT, ARM_STATE, reference, jnp.asarray(z), d)
    tau = np.asarray(sig.feedforward + sig.input_map @ u)
    q, dq = np.asarray(ARM_STATE.q), np.asarray(ARM_STATE.dq)
    q_ref, dq_ref, ddq_ref = signals(z)
    forces = tau - ref.arm_C(q, dq, PLANT_ZETA) @ dq - ref.arm_G(q, PLANT_ZETA) - FRICTION * dq - d
    ddq = np.linalg.solve(ref.arm_M(q, PLANT_ZETA), forces)
    x_dot = np.concatenate([dq_ref - dq, ddq_ref - ddq + A1 @ (dq_ref - dq), field(z)])
    model = sig.drift + sig.input_matrix @ (u + lumped)
    np.testing.assert_allclose(model, x_dot, rtol=1e-12, atol=1e-11)


# --- The vessel's kinematic error system ------------------------------------------------------

B_ETA = np.array([0.5, 0.8, 1.3])
KINEMATIC = error_systems.KinematicErrorSystem(b_eta=B_ETA)
VESSEL = plants.SurfaceVessel(
    inertia=ref.V_M,
    damping=[[0.72, 1.3, 5.8], [0.86, 36.0, 3.0], [-0.1, -2.0, 2.0], [-0.1, -5.0, 3.0], [6, 4, 4]],
)
VESSEL_S = np.array([[0.0, -0.2, 0.1], [0.2, 0.0, -0.3], [0.05, 0.0, 0.0]])
VESSEL_C = np.array([0.1, -0.2, 0.2])
VESSEL_REFERENCE = references.LinearExosystem(
    generator=VESSEL_S, offset=VESSEL_C, initial=[0.0, -12.0, 0.0]
)
ETA, NU, ETA_D = (
    np.array([1.3, -9.2, 0.9]),
    np.array([1.1, -0.7, 0.45]),
    np.array([2.0, -11.0, 0.4]),
)
VESSEL_STATE = plants.VesselState(eta=ETA, nu=NU)


def rotation(psi):
    """R(psi) (4.3) and d R(psi)^T / d psi."""
    c, s = np.cos(psi), np.sin(psi)
    return (
        np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]),
        np.array([[-s, c, 0.0], [-c, -s, 0.0], [0.0, 0.0, 0.0]]),
    )


def kinematic_expected() -> dict:
    """(4.6)-(4.16) by hand, `nu_d'` by the chain rule along `eta' = R nu`, `eta_d' = h`."""
    r, dr_t = rotation(ETA[2])
    h = VESSEL_S @ ETA_D + VESSEL_C
    e_eta = ETA - ETA_D
    w = h - B_ETA * e_eta
    nu_d = r.T @ w
    w_dot = VESSEL_S @ h - B_ETA * (r @ NU - h)
    nu_d_dot = NU[2] * dr_t @ w + r.T @ w_dot
    e_nu = NU - nu_d
    m_inv = np.linalg.inv(ref.V_M)
    g = np.concatenate([m_inv, np.zeros((6, 3))])
    return dict(
        state=np.concatenate([e_nu, e_eta, ETA_D]),
        drift=np.concatenate(
            [m_inv @ (ref.vessel_f(nu_d) - ref.vessel_f(NU)), r @ e_nu - B_ETA * e_eta, h]
        ),
        input_matrix=g,
        disturbance_matrix=g,
        tracking_error=e_eta,
        feedback=e_nu,
        feedforward=ref.V_M @ nu_d_dot + ref.vessel_f(nu_d),
        input_map=np.eye(3),
        nu_d=nu_d,
        nu_d_dot=nu_d_dot,
    )


def test_the_kinematic_error_system_is_4_6_to_4_16():
    signals = KINEMATIC(VESSEL, VESSEL_STATE, VESSEL_REFERENCE, jnp.asarray(ETA_D))
    expected = kinematic_expected()
    for name in ("state", "drift", "input_matrix", "disturbance_matrix", "tracking_error"):
        np.testing.assert_allclose(
            getattr(signals, name), expected[name], rtol=1e-13, atol=1e-13, err_msg=name
        )
    for name in ("feedback", "feedforward", "input_map"):
        np.testing.assert_allclose(
            getattr(signals, name), expected[name], rtol=1e-12, atol=1e-12, err_msg=name
        )
    assert signals.state_blocks == (("e_nu", 0, 3), ("e_eta", 3, 6), ("eta_d", 6, 9))
    nu_d = KINEMATIC.desired_velocity(VESSEL_REFERENCE, jnp.asarray(ETA), jnp.asarray(ETA_D))
    np.testing.assert_allclose(nu_d, expected["nu_d"], rtol=1e-14, atol=1e-14)


def test_the_feed_forward_differentiates_the_kinematic_law_along_the_motion():
    """`nu_d'` in `tau_ff = M nu_d' + f(nu_d)` against a central difference of `nu_d` along
    `eta' = R nu`, `eta_d' = h(eta_d)`."""
    r, _ = rotation(ETA[2])
    h = VESSEL_S @ ETA_D + VESSEL_C

    def nu_d(step):
        eta, eta_d = ETA + step * (r @ NU), ETA_D + step * h
        return np.asarray(KINEMATIC.desired_velocity(VESSEL_REFERENCE, eta, eta_d))

    step = 1e-5
    difference = (nu_d(step) - nu_d(-step)) / (2 * step)
    np.testing.assert_allclose(kinematic_expected()["nu_d_dot"], difference, rtol=1e-8, atol=1e-8)


def test_the_kinematic_model_moves_as_the_vessel_does():
    """With `tau = tau_ff + u`, `X' = F + G_u (u + Delta)` equals `[nu' - nu_d', R nu - h, h]`
    with `M nu' = tau + Delta - f(nu)` (4.1)."""
    u, delta = np.array([3.0, -1.5, 0.8]), np.array([-2.2, 4.0, 0.6])
    signals = KINEMATIC(VESSEL, VESSEL_STATE, VESSEL_REFERENCE, jnp.asarray(ETA_D))
    lumped = KINEMATIC.lumped_uncertainty(
        VESSEL, VESSEL_STATE, VESSEL_REFERENCE, jnp.asarray(ETA_D), delta
    )
    np.testing.assert_array_equal(lumped, delta)
    tau = np.asarray(signals.feedforward + signals.input_map @ u)
    nu_dot = np.linalg.solve(ref.V_M, tau + delta - ref.vessel_f(NU))
    r, _ = rotation(ETA[2])
    h = VESSEL_S @ ETA_D + VESSEL_C
    x_dot = np.concatenate([nu_dot - kinematic_expected()["nu_d_dot"], r @ NU - h, h])
    model = signals.drift + signals.input_matrix @ (u + lumped)
    np.testing.assert_allclose(model, x_dot, rtol=1e-12, atol=1e-11)


# --- Regulation of a control-affine plant -----------------------------------------------------


def affine_drift(x):
    return jnp.array([x[1] - x[0] ** 3, jnp.sin(x[2]) - 0.5 * x[1], x[0] * x[1] - x[2]])


def affine_input_matrix(x):
    return jnp.array([[1.0 + x[2] ** 2, 0.3], [-0.4, 2.0 + jnp.cos(x[0])], [0.7 * x[1], -1.5]])


AFFINE = plants.ControlAffineSystem(affine_drift, affine_input_matrix, 3)
REGULATION = error_systems.RegulationErrorSystem()
X = np.array([0.6, -1.4, 2.2])


def test_regulation_is_the_plant_itself_whatever_the_reference():
    f = np.array([X[1] - X[0] ** 3, np.sin(X[2]) - 0.5 * X[1], X[0] * X[1] - X[2]])
    g = np.array([[1.0 + X[2] ** 2, 0.3], [-0.4, 2.0 + np.cos(X[0])], [0.7 * X[1], -1.5]])
    expected = dict(
        state=X,
        drift=f,
        input_matrix=g,
        disturbance_matrix=g,
        tracking_error=X,
        feedback=np.zeros(2),
        feedforward=np.zeros(2),
        input_map=np.eye(2),
    )
    for reference, z in (
        (references.LinearExosystem(jnp.zeros((0, 0)), jnp.zeros(0), jnp.zeros(0)), np.zeros(0)),
        (references.LinearExosystem(EXO_S, EXO_C, [0.0, 0.0]), np.array([0.8, -1.6])),
    ):
        signals = REGULATION(AFFINE, jnp.asarray(X), reference, jnp.asarray(z))
        for name, value in expected.items():
            np.testing.assert_allclose(
                getattr(signals, name), value, rtol=1e-14, atol=1e-15, err_msg=name
            )
        assert signals.state_blocks == (("x", 0, 3),)
        d = np.array([0.9, -0.35])
        np.testing.assert_array_equal(
            REGULATION.lumped_uncertainty(AFFINE, jnp.asarray(X), reference, z, d), d
        )
        u = np.array([1.2, 0.7])
        tau = signals.feedforward + signals.input_map @ u
        np.testing.assert_allclose(
            signals.drift + signals.input_matrix @ (u + d),
            AFFINE.vector_field(jnp.asarray(X), tau, jnp.asarray(d)),
            rtol=1e-14,
            atol=1e-14,
        )


# --- What every error system shares -----------------------------------------------------------

CASES = {
    "sliding_variable": (
        SLIDING,
        ARM_MODEL,
        ARM_STATE,
        ARM_REFERENCES["function"][0],
        jnp.array([T]),
    ),
    "kinematic": (KINEMATIC, VESSEL, VESSEL_STATE, VESSEL_REFERENCE, jnp.asarray(ETA_D)),
    "regulation": (
        REGULATION,
        AFFINE,
        jnp.asarray(X),
        references.LinearExosystem(jnp.zeros((0, 0)), jnp.zeros(0), jnp.zeros(0)),
        jnp.zeros(0),
    ),
}


@pytest.mark.parametrize("name", list(CASES))
def test_the_named_blocks_cover_the_state_and_have_observables(name):
    """`state_blocks` split `X` into consecutive blocks, each named by a `state.<block>`
    observable the application declares, beside the tracking error, feedback and lumped
    uncertainty."""
    system, model, state, reference, z = CASES[name]
    signals = system(model, state, reference, z)
    blocks = signals.state_blocks
    assert blocks[0][1] == 0 and blocks[-1][2] == signals.state.shape[0]
    assert all(a[2] == b[1] for a, b in zip(blocks, blocks[1:], strict=False))
    from robust_adp.app.observables import (
        error_system_observables,
        plant_observables,
        reference_observables,
    )

    plant = plant_observables(model)
    tracked = None if system.tracks is None else plant[f"state.{system.tracks}"]
    observables = error_system_observables(system, plant, reference_observables(reference, tracked))
    assert {k.removeprefix("state.") for k in observables if k.startswith("state.")} == {
        block for block, _, _ in blocks
    }
    assert {"tracking_error", "feedback", "lumped_uncertainty"} <= set(observables)


@pytest.mark.parametrize("name", list(CASES))
def test_error_signals_vmap_over_states(name):
    """Batched states give the single states' signals, row by row."""
    system, model, state, reference, z = CASES[name]
    scales = jnp.array([1.0, -0.7, 1.3])
    states = jax.tree.map(lambda x: scales.reshape((3,) + (1,) * x.ndim) * x, state)
    batched = jax.vmap(lambda s: system(model, s, reference, z))(states)
    for i in range(3):
        single = system(model, jax.tree.map(lambda x, i=i: x[i], states), reference, z)
        for a, b in zip(jax.tree.leaves(batched), jax.tree.leaves(single), strict=True):
            np.testing.assert_allclose(a[i], b, rtol=1e-14, atol=1e-14)


def test_the_registry_names_the_configurable_error_systems():
    assert error_systems.ERROR_SYSTEMS == {
        "sliding_variable": error_systems.SlidingVariableErrorSystem,
        "kinematic": error_systems.KinematicErrorSystem,
    }
    assert (SLIDING.tracks, KINEMATIC.tracks, REGULATION.tracks) == ("q", "eta", None)


@pytest.mark.parametrize(
    "a1, message",
    [
        ([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], "a1"),
        ([[2.0, 3.0], [3.0, 2.0]], "a1: must have eigenvalues with positive real part"),
        ([[1.0, 4.0], [1.0, 1.0]], "a1: must have eigenvalues with positive real part"),
    ],
)
def test_a_sliding_gain_without_positive_real_eigenvalues_is_refused(a1, message):
    """Not square; symmetric with eigenvalues 5 and -1; not symmetric, with a positive
    diagonal and trace but eigenvalues 3 and -1."""
    with pytest.raises(ValueError, match=message):
        error_systems.SlidingVariableErrorSystem(a1=a1)


@pytest.mark.parametrize("b_eta", [0.0, -0.5, [0.5, -0.1, 1.0]])
def test_a_kinematic_gain_that_is_not_positive_is_refused(b_eta):
    with pytest.raises(ValueError, match="b_eta"):
        error_systems.KinematicErrorSystem(b_eta=b_eta)
