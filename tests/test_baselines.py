"""Classical baseline controllers in the closed-loop machinery: PD and PID on the joint error,
computed torque with the model known, LQR about an equilibrium. Each law against its formula,
each loop against a closed form or its linearisation, the Riccati solver against SciPy."""

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from click.testing import CliRunner

import robust_adp as radp
from robust_adp import controllers, plants
from robust_adp.app import sweep_dataset
from robust_adp.app._lqr_record import lqr_record
from robust_adp.app.cli import main
from robust_adp.app.config import load_config

from . import _arm, _nondegenerate
from .conftest import CONFIGS

# The arm of arm_rise.toml with the learner and the probing taken out.
BASELINE = ('learner="none"', 'probing="none"')
# ... and nothing but the law: no disturbance, a reference at rest at q_ref = (0.3, 0.2).
AT_REST = (
    *BASELINE,
    'disturbance="zero"',
    "reference.generator=[[0.0, 0.0], [0.0, 0.0]]",
    "reference.initial=[0.3, 0.2]",
)
TIGHT = _arm.solver(rtol=1e-10, atol=1e-10)
ZETA = np.array([5.0, 1.0, 1.0, 1.2, 9.81])


def arm_matrices(zeta, q, dq):
    """M, C, G of (3.30)-(3.31) in NumPy."""
    z1, z2, z3, z4, z5 = zeta
    c2, s2 = np.cos(q[1]), np.sin(q[1])
    m = np.array([[z1 + 2 * z2 * c2, z3 + z2 * c2], [z3 + z2 * c2, z3]])
    c = np.array([[-z2 * s2 * dq[1], -z2 * s2 * (dq[0] + dq[1])], [z2 * s2 * dq[0], 0.0]])
    g = np.array([z4 * np.cos(q[0]) + z5 * np.cos(q[0] + q[1]), z5 * np.cos(q[0] + q[1])])
    return m, c, g


def inputs_at(q, dq, position, velocity, acceleration, model=None):
    return controllers.ControllerInputs(
        feedback=jnp.zeros(2),
        plant_state=plants.MechanicalState(q=jnp.asarray(q), dq=jnp.asarray(dq)),
        reference=radp.references.ReferenceSignals(
            position=jnp.asarray(position),
            velocity=jnp.asarray(velocity),
            acceleration=jnp.asarray(acceleration),
        ),
        model=plants.TwoLinkArm(zeta=ZETA) if model is None else model,
    )


RANDOM = np.random.default_rng(17)
STATES = [RANDOM.normal(scale=2.0, size=(5, 2)) for _ in range(6)]  # q, dq, q_ref, its rates


# --- the laws against their formulas ------------------------------------------------------


@pytest.mark.parametrize("state", STATES)
def test_pd_and_pid_laws_are_their_formulas(state):
    q, dq, position, velocity, acceleration = state
    inputs = inputs_at(q, dq, position, velocity, acceleration)
    e, de = position - q, velocity - dq
    kp, ki, kd = np.array([1500.0, 1000.0]), np.array([300.0, 200.0]), np.array([150.0, 60.0])
    term, rate = controllers.PD(kp=kp, kd=kd).control(0.0, inputs, None)
    np.testing.assert_allclose(term, kp * e + kd * de, rtol=1e-14)
    assert rate is None
    pid = controllers.PID(kp=kp, ki=ki, kd=kd)
    np.testing.assert_array_equal(pid.initial_state(inputs).error_integral, 0.0)
    integral = RANDOM.normal(size=2)
    term, rate = pid.control(
        0.0, inputs, controllers.PIDState(error_integral=jnp.asarray(integral))
    )
    np.testing.assert_allclose(term, kp * e + ki * integral + kd * de, rtol=1e-14)
    np.testing.assert_allclose(rate.error_integral, e, rtol=1e-15)


@pytest.mark.parametrize("state", STATES)
def test_computed_torque_is_its_formula_with_the_loops_model(state):
    q, dq, position, velocity, acceleration = state
    # The model differs from the plant: the law must use the model's M, C, G, F.
    zeta, friction = ZETA * np.array([1.2, 0.8, 1.1, 0.9, 1.0]), np.array([0.3, 0.7])
    model = plants.TwoLinkArm(zeta=zeta, viscous_friction=friction)
    inputs = inputs_at(q, dq, position, velocity, acceleration, model=model)
    kp, kd = np.array([900.0, 400.0]), np.array([60.0, 40.0])
    term, _ = controllers.ComputedTorque(kp=kp, kd=kd).control(0.0, inputs, None)
    m, c, g = arm_matrices(zeta, q, dq)
    e, de = position - q, velocity - dq
    expected = m @ (acceleration + kd * de + kp * e) + c @ dq + g + friction * dq
    np.testing.assert_allclose(term, expected, rtol=1e-13)


# --- the loops ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def pd_run():
    loop = _arm.loop("arm_pd", *BASELINE)
    return loop, _arm.simulate(loop, 4.0, **_arm.settings("arm_pd"))


def test_pd_keeps_the_disturbed_arm_within_a_small_tracking_error(pd_run):
    """arm_pd.toml (the thesis's arm, reference and 50 N m disturbance): from |e(0)| = 3 rad
    the error settles within 0.1 rad in one second and stays there."""
    loop, traj = pd_run
    assert isinstance(loop.controller, controllers.PD)
    assert isinstance(loop.learner, radp.learning.NoLearner)
    assert bool(traj.ok)
    error = np.abs(np.asarray(traj.tracking_error))
    assert error[0].max() == pytest.approx(3.0)
    settled = error[np.asarray(traj.sample_ts) >= 1.0]
    # Measured: at most 0.030 and 0.058 rad over the last 2 s (gains 1500, 1000 / 150, 60).
    assert settled.max(axis=0) == pytest.approx([0.03, 0.06], abs=0.015)


@pytest.fixture(scope="module")
def at_rest_runs():
    pd = _arm.loop("arm_pd", *AT_REST)
    pid = _arm.loop(
        "arm_pd",
        *AT_REST,
        'controller={kind="pid", kp=[1500.0, 1000.0], ki=[5000.0, 5000.0], kd=[150.0, 60.0]}',
    )
    return {
        name: (loop, _arm.simulate(loop, 4.0, **TIGHT)) for name, loop in (("pd", pd), ("pid", pid))
    }


def test_pd_leaves_the_gravity_offset_and_pid_removes_it(at_rest_runs):
    """At rest PD settles where `kp e = G(q_ref - e)`; the integral of PID removes that offset."""
    loop, traj = at_rest_runs["pd"]
    e = np.asarray(traj.tracking_error[-1])
    _, _, gravity = arm_matrices(ZETA, np.array([0.3, 0.2]) - e, np.zeros(2))
    np.testing.assert_allclose(np.asarray(loop.controller.kp) * e, gravity, rtol=1e-6)
    assert np.all(np.abs(e) > 5e-3)
    _, traj = at_rest_runs["pid"]
    assert bool(traj.ok)
    np.testing.assert_allclose(traj.tracking_error[-1], 0.0, atol=1e-6)
    # The integral state is the integral of the error: at rest with e = 0, ki int e = G(q_ref).
    integral = np.asarray(traj.final_state.controller.error_integral)
    _, _, gravity = arm_matrices(ZETA, np.array([0.3, 0.2]), np.zeros(2))
    np.testing.assert_allclose(5000.0 * integral, gravity, rtol=1e-6)


def second_order_error(kp, kd, e0, de0, t):
    """The solution of `e'' + kd e' + kp e = 0` from `(e0, de0)` (distinct roots)."""
    root = np.sqrt(complex(kd**2 - 4 * kp))
    r1, r2 = (-kd + root) / 2, (-kd - root) / 2
    c1 = (de0 - r2 * e0) / (r1 - r2)
    c2 = e0 - c1
    return np.real(c1 * np.exp(r1 * t) + c2 * np.exp(r2 * t))


@pytest.fixture(scope="module")
def computed_torque_run():
    gains = 'controller={kind="computed_torque", kp=[25.0, 100.0], kd=[6.0, 25.0]}'
    loop = _arm.loop("arm_computed_torque", *BASELINE, 'disturbance="zero"', gains)
    return loop, _arm.simulate(loop, 3.0, **TIGHT)


def test_computed_torque_with_the_exact_model_gives_the_closed_form_error(computed_torque_run):
    """Model = plant, no disturbance: `e'' + kd e' + kp e = 0` per joint. Joint 1 is
    underdamped (roots -3 +- 4i), joint 2 overdamped (roots -5, -20)."""
    loop, traj = computed_torque_run
    assert bool(traj.ok)
    t = np.asarray(traj.sample_ts)
    e0 = np.array([0.0, 3.0]) - np.array([0.5, 0.0])  # q_ref(0) - q(0)
    de0 = np.array([3.0, 0.0]) - np.array([0.9, 0.8])  # q_ref'(0) - q'(0)
    expected = np.stack(
        [
            second_order_error(k, d, a, b, t)
            for k, d, a, b in zip((25.0, 100.0), (6.0, 25.0), e0, de0, strict=True)
        ],
        axis=1,
    )
    np.testing.assert_allclose(traj.tracking_error, expected, rtol=0, atol=1e-7)
    # Exponential decay at the slowest rate, 3/s: below 1e-3 of the start after 3 s.
    assert np.abs(np.asarray(traj.tracking_error[-1])).max() < 1e-3 * np.abs(e0).max()


def test_computed_torque_keeps_the_disturbed_arm_close():
    """arm_computed_torque.toml with its 50 N m disturbance: bounded by `|M^-1 d| / kp`."""
    loop = _arm.loop("arm_computed_torque")
    traj = _arm.simulate(loop, 2.0, **_arm.settings("arm_computed_torque"))
    assert bool(traj.ok)
    settled = np.abs(np.asarray(traj.tracking_error))[np.asarray(traj.sample_ts) >= 1.0]
    # Measured: 0.023 and 0.056 rad (kp = 900, kd = 60).
    assert settled.max(axis=0) == pytest.approx([0.023, 0.056], abs=0.01)


# --- the Riccati solver and LQR -----------------------------------------------------------


def random_problem(seed: int):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 7))
    m = int(rng.integers(1, n + 1))
    a = rng.normal(size=(n, n)) * rng.choice([0.3, 1.0, 3.0])  # often unstable
    b = rng.normal(size=(n, m))
    lq, lr = rng.normal(size=(n, n)), rng.normal(size=(m, m))
    return a, b, lq @ lq.T + 0.1 * np.eye(n), lr @ lr.T + 0.5 * np.eye(m)


@pytest.mark.parametrize("seed", range(12))
def test_riccati_solution_and_gain_equal_scipys(seed):
    a, b, q, r = random_problem(seed)
    p = np.asarray(jax.jit(controllers.solve_continuous_are)(a, b, q, r))
    p_scipy = scipy.linalg.solve_continuous_are(a, b, q, r)
    gain, gain_scipy = np.linalg.solve(r, b.T @ p), np.linalg.solve(r, b.T @ p_scipy)
    assert np.linalg.norm(p - p_scipy) <= 1e-10 * np.linalg.norm(p_scipy)
    assert np.linalg.norm(gain - gain_scipy) <= 1e-10 * np.linalg.norm(gain_scipy)
    assert np.linalg.eigvals(a - b @ gain).real.max() < 0


def test_lyapunov_solve_and_bass_gain():
    a, b, q, _ = random_problem(3)
    x = controllers.solve_lyapunov(jnp.asarray(a), jnp.asarray(q))
    np.testing.assert_allclose(x, scipy.linalg.solve_continuous_lyapunov(a.T, -q), rtol=1e-10)
    gain = controllers.stabilising_gain(jnp.asarray(a), jnp.asarray(b))
    beta = np.linalg.norm(a) + 1
    # Every eigenvalue on Re = -beta (repeated ones: computed to about sqrt(eps) only).
    np.testing.assert_allclose(np.linalg.eigvals(a - b @ gain).real, -beta, rtol=1e-6)


def test_riccati_gain_gradient_in_q_and_r_matches_scipy_finite_differences():
    a, b, q, r = random_problem(5)
    weights = np.random.default_rng(0).normal(size=(b.shape[1], a.shape[0]))

    def ours(q, r):
        p = controllers.solve_continuous_are(jnp.asarray(a), jnp.asarray(b), q, r)
        return jnp.sum(weights * jnp.linalg.solve(r, b.T @ p))

    def theirs(q, r):
        p = scipy.linalg.solve_continuous_are(a, b, q, r)
        return np.sum(weights * np.linalg.solve(r, b.T @ p))

    grad_q, grad_r = jax.grad(ours, argnums=(0, 1))(jnp.asarray(q), jnp.asarray(r))
    forward_r = jax.jacfwd(ours, argnums=1)(jnp.asarray(q), jnp.asarray(r))
    h = 1e-6
    for i, j in ((0, 0), (0, 1), (1, 2)):
        if max(i, j) >= q.shape[0]:
            continue
        bump = np.zeros_like(q)
        bump[i, j] = bump[j, i] = 1.0
        fd = (theirs(q + h * bump, r) - theirs(q - h * bump, r)) / (2 * h)
        assert float(jnp.sum(grad_q * bump)) == pytest.approx(fd, rel=1e-6, abs=1e-9)
    bump = np.zeros_like(r)
    bump[0, 0] = 1.0
    fd = (theirs(q, r + h * bump) - theirs(q, r - h * bump)) / (2 * h)
    assert float(grad_r[0, 0]) == pytest.approx(fd, rel=1e-6)
    assert float(forward_r[0, 0]) == pytest.approx(fd, rel=1e-6)


def test_riccati_gain_gradient_in_a_and_b_matches_scipy_finite_differences():
    """Every entry of the reverse-mode gradient with respect to the linearisation `(A, B)`
    (through which model parameters and the equilibrium reach the gain)."""
    a, b, q, r = random_problem(4)
    weights = np.random.default_rng(1).normal(size=(b.shape[1], a.shape[0]))

    def ours(a, b):
        p = controllers.solve_continuous_are(a, b, jnp.asarray(q), jnp.asarray(r))
        return jnp.sum(weights * jnp.linalg.solve(r, b.T @ p))

    def theirs(a, b):
        p = scipy.linalg.solve_continuous_are(a, b, q, r)
        return np.sum(weights * np.linalg.solve(r, b.T @ p))

    gradients = jax.grad(ours, argnums=(0, 1))(jnp.asarray(a), jnp.asarray(b))
    h = 1e-6
    for which, gradient in enumerate(gradients):
        point = [a, b]
        expected = np.zeros(point[which].shape)
        for index in np.ndindex(expected.shape):
            bump = np.zeros(expected.shape)
            bump[index] = h
            up = [x + bump if k == which else x for k, x in enumerate(point)]
            down = [x - bump if k == which else x for k, x in enumerate(point)]
            expected[index] = (theirs(*up) - theirs(*down)) / (2 * h)
        np.testing.assert_allclose(gradient, expected, rtol=1e-5, atol=1e-7)


# A pendulum held at 0.3 rad from upright (theta = 0): open-loop unstable there.
PENDULUM_A, PENDULUM_C, PENDULUM_B, THETA_EQ = 9.81, 0.1, 2.0, 0.3
U_EQ = -PENDULUM_A * np.sin(THETA_EQ) / PENDULUM_B


def pendulum_drift(x):
    return jnp.array([x[1], PENDULUM_A * jnp.sin(x[0]) - PENDULUM_C * x[1]])


def pendulum_input_matrix(x):
    return jnp.array([[0.0], [PENDULUM_B]])


def pendulum_loop(x0) -> radp.ClosedLoop:
    system = plants.ControlAffineSystem(pendulum_drift, pendulum_input_matrix, 2)
    return radp.ClosedLoop(
        plant=system,
        reference=radp.references.LinearExosystem(jnp.zeros((0, 0)), jnp.zeros(0), jnp.zeros(0)),
        error_system=radp.error_systems.RegulationErrorSystem(),
        initial=jnp.asarray(x0),
        disturbance=radp.disturbances.ZeroDisturbance(1),
        controller=controllers.LQR(
            Q=np.diag([10.0, 1.0]), R=[[0.5]], x_eq=[THETA_EQ, 0.0], u_eq=[U_EQ]
        ),
        probing=radp.probing.NoProbing(1),
    )


def closed_loop_jacobian(loop, x_eq):
    """d(plant rate)/d(plant state) of the whole loop at the equilibrium, flattened."""
    y0 = loop.init()
    flat, unravel = jax.flatten_util.ravel_pytree(y0.plant)

    def rate(x):
        y = eqx.tree_at(lambda s: s.plant, y0, unravel(x))
        return jax.flatten_util.ravel_pytree(loop.vector_field(0.0, y).plant)[0]

    return np.asarray(jax.jacfwd(rate)(jnp.asarray(x_eq)))


def test_lqr_stabilises_the_pendulum_at_its_equilibrium():
    loop = pendulum_loop([THETA_EQ + 0.4, -0.5])
    a = np.array([[0.0, 1.0], [PENDULUM_A * np.cos(THETA_EQ), -PENDULUM_C]])
    b = np.array([[0.0], [PENDULUM_B]])
    assert np.linalg.eigvals(a).real.max() > 0  # unstable without the law
    linear = loop.controller.linearisation(loop.model, loop.initial)
    np.testing.assert_allclose(linear[0], a, rtol=1e-14)
    np.testing.assert_allclose(linear[1], b, rtol=1e-14)
    p = scipy.linalg.solve_continuous_are(a, b, np.diag([10.0, 1.0]), [[0.5]])
    gain = np.linalg.solve([[0.5]], b.T @ p)
    np.testing.assert_allclose(loop.controller.gain(loop.model, loop.initial), gain, rtol=1e-10)
    jacobian = closed_loop_jacobian(loop, [THETA_EQ, 0.0])
    np.testing.assert_allclose(jacobian, a - b @ gain, rtol=1e-10, atol=1e-12)
    assert np.linalg.eigvals(jacobian).real.max() < -0.5
    traj = _arm.simulate(loop, 8.0, **TIGHT)
    assert bool(traj.ok)
    np.testing.assert_allclose(traj.final_state.plant, [THETA_EQ, 0.0], atol=1e-5)
    np.testing.assert_allclose(traj.plant_input[-1], [U_EQ], rtol=1e-5)


ARM_Q_EQ = np.array([0.5, 0.2])
ARM_LQR = (
    'controller={kind="lqr", Q=[[100.0, 0.0, 0.0, 0.0], [0.0, 100.0, 0.0, 0.0], '
    "[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]], R=[[0.01, 0.0], [0.0, 0.01]], "
    f"x_eq=[{ARM_Q_EQ[0]}, {ARM_Q_EQ[1]}, 0.0, 0.0], "
    f"u_eq=[{float(arm_matrices(ZETA, ARM_Q_EQ, np.zeros(2))[2][0])!r}, "
    f"{float(arm_matrices(ZETA, ARM_Q_EQ, np.zeros(2))[2][1])!r}]}}"
)


def test_lqr_stabilises_the_arm_at_rest_at_a_pose():
    """The Euler-Lagrange arm about `(q_eq, 0)` with `u_eq = G(q_eq)`: the linearisation is
    `A = [[0, I], [-M^-1 dG/dq, 0]]`, `B = [0; M^-1]`, and the loop's Jacobian `A - B K`."""
    loop = _arm.loop("arm_rise", *BASELINE, 'disturbance="zero"', ARM_LQR, "initial.q=[0.6, 0.1]")
    m, _, _ = arm_matrices(ZETA, ARM_Q_EQ, np.zeros(2))
    s12 = np.sin(ARM_Q_EQ.sum())
    dgravity = np.array(
        [[-1.2 * np.sin(ARM_Q_EQ[0]) - 9.81 * s12, -9.81 * s12], [-9.81 * s12, -9.81 * s12]]
    )
    m_inv = np.linalg.inv(m)
    a = np.block([[np.zeros((2, 2)), np.eye(2)], [-m_inv @ dgravity, np.zeros((2, 2))]])
    b = np.vstack([np.zeros((2, 2)), m_inv])
    linear = loop.controller.linearisation(loop.model, loop.initial)
    np.testing.assert_allclose(linear[0], a, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(linear[1], b, rtol=1e-12, atol=1e-12)
    p = scipy.linalg.solve_continuous_are(a, b, loop.controller.Q, loop.controller.R)
    gain = np.linalg.solve(loop.controller.R, b.T @ p)
    np.testing.assert_allclose(loop.controller.gain(loop.model, loop.initial), gain, rtol=1e-10)
    jacobian = closed_loop_jacobian(loop, [*ARM_Q_EQ, 0.0, 0.0])
    np.testing.assert_allclose(jacobian, a - b @ gain, rtol=1e-9, atol=1e-9)
    assert np.linalg.eigvals(jacobian).real.max() < -1.0
    # What a run records of it (metrics.json, `lqr`): the same A, B, K and eigenvalues.
    record = lqr_record(loop)
    np.testing.assert_allclose(record["A"], a, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(record["B"], b, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(record["K"], gain, rtol=1e-10)
    recorded = np.asarray(record["closed_loop_eigenvalues"]["real"]) + 1j * np.asarray(
        record["closed_loop_eigenvalues"]["imag"]
    )
    expected = np.linalg.eigvals(a - b @ gain)
    np.testing.assert_allclose(np.sort_complex(recorded), np.sort_complex(expected), rtol=1e-8)
    assert np.all(np.diff(recorded.real) >= 0) and recorded.real.max() < -1.0
    traj = _arm.simulate(loop, 4.0, **TIGHT)
    assert bool(traj.ok)
    np.testing.assert_allclose(traj.final_state.plant.q, ARM_Q_EQ, atol=1e-5)


# --- validation ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "build, message",
    [
        (lambda: controllers.PD(kp=[-1.0, 2.0], kd=1.0), "kp: must be positive"),
        (lambda: controllers.PD(kp=[[1.0]], kd=1.0), "kp: must be a number or one entry per"),
        (lambda: controllers.PID(kp=1.0, ki=-1.0, kd=1.0), "ki: must be non-negative"),
        (lambda: controllers.ComputedTorque(kp=1.0, kd=0.0), "kd: must be positive"),
        (
            lambda: controllers.LQR(Q=[[1.0, 0.0], [0.0, -1.0]], R=[[1.0]], x_eq=[0, 0], u_eq=[0]),
            "Q: must be positive semi-definite",
        ),
        (
            lambda: controllers.LQR(Q=[[1.0, 2.0], [0.0, 1.0]], R=[[1.0]], x_eq=[0, 0], u_eq=[0]),
            "Q: must be symmetric",
        ),
        (
            lambda: controllers.LQR(Q=np.eye(2), R=[[0.0]], x_eq=[0, 0], u_eq=[0]),
            "R: must be positive definite",
        ),
        (
            lambda: controllers.LQR(Q=np.eye(2), R=[[1.0]], x_eq=[0, 0, 0], u_eq=[0]),
            r"x_eq: must have shape \(2,\)",
        ),
        (
            lambda: controllers.LQR(Q=np.eye(2), R=[[1.0]], x_eq=[0, 0], u_eq=[0, 1]),
            r"u_eq: must have shape \(1,\)",
        ),
    ],
)
def test_baselines_reject_bad_parameters(build, message):
    with pytest.raises(ValueError, match=message):
        build()


@pytest.mark.parametrize(
    "overrides, message",
    [
        (
            ['controller={kind="pd", kp=[1.0, 2.0, 3.0], kd=1.0}'],
            r"controller\.kp: has 3 entries, the plant has 2 joints",
        ),
        (
            ['controller={kind="lqr", Q=[[1.0, 0.0], [0.0, 1.0]], R=[[1.0, 0.0], [0.0, 1.0]], '
             "x_eq=[0.0, 0.0], u_eq=[0.0, 0.0]}"],
            r"controller\.x_eq: has 2 entries, the plant state has 4",
        ),
    ],
)  # fmt: skip
def test_baseline_that_does_not_fit_the_arm_is_named(overrides, message):
    with pytest.raises(ValueError, match=message):
        load_config(CONFIGS / "arm_rise.toml", [*BASELINE, *overrides])


@pytest.mark.parametrize(
    "controller, message",
    [
        ('controller={kind="pd", kp=1.0, kd=1.0}', "PD acts on joint errors"),
        (
            'controller={kind="computed_torque", kp=1.0, kd=1.0}',
            "ComputedTorque acts on joint errors",
        ),
    ],
)
def test_joint_space_laws_refuse_the_vessel(controller, message):
    with pytest.raises(ValueError, match=message):
        load_config(CONFIGS / "vessel_no_ndo.toml", [controller, 'learner="none"'])


# --- configs and the CLI ------------------------------------------------------------------


@pytest.mark.parametrize(
    "name, kind", [("arm_pd", controllers.PD), ("arm_computed_torque", controllers.ComputedTorque)]
)
def test_baseline_configs_run_from_the_cli(name, kind, tmp_path):
    study = _arm.config(name)
    assert isinstance(study.loop.controller, kind)
    assert isinstance(study.loop.learner, radp.learning.NoLearner)
    assert isinstance(study.loop.probing, radp.probing.NoProbing)
    out = tmp_path / name
    args = ["run", str(CONFIGS / f"{name}.toml"), "--set", "sim.t1=1", "--no-figures"]
    result = CliRunner().invoke(
        main, [*args, "--out", str(out), "--quiet"], env={"ROBUST_ADP_CACHE": ""}
    )
    assert result.exit_code == 0, result.output
    assert (out / "metrics.json").is_file()


def test_pd_gains_sweep_with_forward_sensitivities():
    """The gains are array leaves: a sweep over `controller.kp` runs them batched, and its
    forward-mode `d_rmse` agrees with the finite difference between neighbouring variants."""
    study = load_config(CONFIGS / "arm_pd.toml", ["sim.t1=0.5"])
    values = [500.0, 1495.0, 1500.0, 1505.0, 4500.0]
    data = sweep_dataset(
        study.loop,
        [radp.Grid("controller.kp", values)],
        sim=study.sim,
        metrics=study.metrics,
        sensitivities=True,
    )
    assert list(data["status"].values) == ["ok"] * 5
    rmse = data["rmse"].values
    assert np.all(np.diff(rmse[[0, 2, 4]]) < 0)  # stiffer PD, smaller error
    derivative = float(data["d_rmse"].values[2, 0])
    assert derivative < 0
    assert derivative == pytest.approx((rmse[3] - rmse[1]) / 10.0, rel=1e-2)


# --- LQR with dense weights, about a non-zero equilibrium input, on its own g(x) --------------


def test_lqr_with_dense_weights_is_scipys_gain_about_its_equilibrium():
    """The LQR of `tests._nondegenerate.AFFINE` (3 states, 2 inputs, `g` depending on `x`)
    about a point with a non-zero input, with `Q` and `R` neither diagonal nor scaled
    identities: `(A, B)` equal central differences of the NumPy dynamics, `K` equals SciPy's
    CARE gain, and the law is `u_eq - K (x - x_eq)` at other states."""
    nd = _nondegenerate
    x_eq, u_eq = np.array([0.3, -0.2, 0.5]), np.array([0.7, -1.1])
    q = np.array([[4.0, 1.0, -0.5], [1.0, 3.0, 0.8], [-0.5, 0.8, 2.0]])
    r = np.array([[2.0, 0.6], [0.6, 0.9]])
    lqr = controllers.LQR(Q=q, R=r, x_eq=x_eq, u_eq=u_eq)
    loop = radp.ClosedLoop(
        plant=nd.AFFINE,
        reference=radp.references.LinearExosystem(jnp.zeros((0, 0)), jnp.zeros(0), jnp.zeros(0)),
        error_system=radp.error_systems.RegulationErrorSystem(),
        initial=jnp.asarray(x_eq),
        disturbance=radp.disturbances.ZeroDisturbance(2),
        controller=lqr,
        probing=radp.probing.NoProbing(2),
    )
    x = np.array([0.9, 0.1, -0.4])

    @eqx.filter_jit
    def evaluate(loop, x):
        state = eqx.tree_at(lambda s: s.plant, loop.init(), x)
        a, b = loop.controller.linearisation(loop.model, loop.initial)
        gain = loop.controller.gain(loop.model, loop.initial)
        return a, b, gain, loop.signals(0.0, state).plant_input

    a, b, ours, plant_input = evaluate(loop, jnp.asarray(x))
    h = 1e-6
    a_fd = np.stack(
        [
            (nd.affine_numpy(x_eq + h * e, u_eq, 0.0) - nd.affine_numpy(x_eq - h * e, u_eq, 0.0))
            / (2 * h)
            for e in np.eye(3)
        ],
        axis=1,
    )
    b_fd = np.stack(
        [
            (nd.affine_numpy(x_eq, u_eq + h * e, 0.0) - nd.affine_numpy(x_eq, u_eq - h * e, 0.0))
            / (2 * h)
            for e in np.eye(2)
        ],
        axis=1,
    )
    np.testing.assert_allclose(a, a_fd, rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(b, b_fd, rtol=1e-7, atol=1e-8)
    p = scipy.linalg.solve_continuous_are(np.asarray(a), np.asarray(b), q, r)
    gain = np.linalg.solve(r, np.asarray(b).T @ p)
    np.testing.assert_allclose(ours, gain, rtol=1e-9)
    np.testing.assert_allclose(plant_input, u_eq - gain @ (x - x_eq), rtol=1e-9, atol=1e-12)
