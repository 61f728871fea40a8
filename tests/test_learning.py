import equinox as eqx
import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

import robust_adp as radp
from robust_adp import learning, metrics

from . import _arm, _nondegenerate
from . import scipy_reference as ref


def random_augmented_states(count: int, seed: int = 0):
    keys = jr.split(jr.key(seed), 3)
    e1 = jr.normal(keys[0], (count, 2))
    s = jr.normal(keys[1], (count, 2)) * 3
    q_ref = jr.uniform(keys[2], (count, 2), minval=-3, maxval=3)
    return e1, s, q_ref


def hjb_residuals(loop, weights, count=64):
    e1, s, q_ref = random_augmented_states(count)

    def one(e1, s, q_ref):
        signals = _arm.signals_at(loop, e1, s, q_ref)
        return loop.learner.bellman_error(signals, weights, weights)[0], e1, s

    return jax.vmap(one)(e1, s, q_ref)


def test_known_solution_solves_the_hjb_with_the_resolved_readings():
    delta, _, _ = hjb_residuals(_arm.loop("arm_rise"), _arm.W_STAR)
    assert float(jnp.max(jnp.abs(delta))) < 1e-8


def test_printed_a1_leaves_the_residual_derived_in_the_equations_doc():
    loop = _arm.loop("arm_rise", "error_system.a1=[[15.6, 10.6], [10.6, 10.6]]")
    delta, e1, _ = hjb_residuals(loop, _arm.W_STAR)
    expected = 0.8 * e1[:, 0] * e1[:, 1] - 1.2 * e1[:, 1] ** 2
    assert float(jnp.max(jnp.abs(delta))) > 1e-2
    np.testing.assert_allclose(delta, expected, atol=1e-9)


def test_printed_actor_factor_leaves_half_the_squared_sliding_variable():
    loop = _arm.loop("arm_rise", "learner.actor_factor=0.5")
    delta, _, s = hjb_residuals(loop, _arm.W_STAR)
    np.testing.assert_allclose(delta, 0.5 * jnp.sum(s**2, axis=1), atol=1e-9)


def test_bellman_error_matches_independent_implementation():
    loop = _arm.loop("arm_rise")
    e1, s, q_ref = random_augmented_states(8, seed=3)
    weights = jnp.linspace(-1, 2, 8)
    for i in range(8):
        signals = _arm.signals_at(loop, e1[i], s[i], q_ref[i])
        ours = loop.learner.bellman_error(signals, weights, weights)[0]
        x = np.concatenate([e1[i], s[i], q_ref[i]])
        theirs = ref.arm_hjb_residual(x, np.asarray(weights))
        np.testing.assert_allclose(ours, theirs, rtol=1e-11, atol=1e-11)


def test_basis_jacobian_against_finite_differences():
    basis = learning.ThesisArmBasis()
    x = jnp.array([0.3, -0.7, 1.1, 0.4, -2.0, 0.9])
    h = 1e-6
    columns = [
        (basis(x + h * jnp.eye(6)[k]) - basis(x - h * jnp.eye(6)[k])) / (2 * h) for k in range(6)
    ]
    np.testing.assert_allclose(basis.jacobian(x), jnp.stack(columns, axis=1), atol=1e-8)
    # The cos q2 terms make the e1_2 and q_ref2 columns non-zero for s-terms.
    assert float(jnp.abs(basis.jacobian(x)[4, 5])) > 0.1


def test_table_3_1_weights_give_the_printed_convergence_errors():
    rise = jnp.array([1.9550, -4.0293, 2.9487, 2.4950, 0.9946, 0.9915, 0.9828, 0.4999])
    tv_rise = jnp.array([1.9687, -4.0166, 3.0277, 2.4987, 0.9996, 0.9998, 0.9996, 0.4991])
    assert float(metrics.weight_error(rise, _arm.W_STAR)) == pytest.approx(0.0771, abs=5e-5)
    assert float(metrics.weight_error(tv_rise, _arm.W_STAR)) == pytest.approx(0.0450, abs=5e-5)


@pytest.mark.parametrize("name", ["arm_rise", "arm_tv_rise"])
def test_loop_started_at_the_ideal_weights_stays_there(name):
    ideal = _arm.W_STAR
    loop = eqx.tree_at(
        lambda l: (l.learner.critic_weights0, l.learner.actor_weights0),
        _arm.loop(name),
        (ideal, ideal),
    )
    traj = _arm.simulate(loop, 3.0, **_arm.settings(name), output_dt=0.5)
    weights = traj.states.learner
    np.testing.assert_allclose(weights.critic_weights, np.broadcast_to(ideal, (7, 8)), atol=1e-8)
    np.testing.assert_allclose(weights.actor_weights, np.broadcast_to(ideal, (7, 8)), atol=1e-8)


def test_covariance_update_keeps_symmetry_and_decreases():
    loop = _arm.loop("arm_rise")
    e1, s, q_ref = random_augmented_states(1, seed=5)
    signals = _arm.signals_at(loop, e1[0], s[0], q_ref[0])
    out = loop.learner(signals, loop.learner.init())
    d_lam = out.state_derivative.covariance
    np.testing.assert_allclose(d_lam, d_lam.T, atol=0)
    eigenvalues = jnp.linalg.eigvalsh(d_lam)
    assert float(eigenvalues[-1]) <= 1e-12 * float(jnp.abs(eigenvalues[0]))
    assert float(eigenvalues[0]) < 0


def test_covariance_reset_policy():
    policy = learning.CovarianceReset(phi0=20.0, phi1=12.0)
    lam = jnp.diag(jnp.array([15.0, 13.0, 30.0]))
    assert float(policy.condition(lam)) == pytest.approx(1.0)
    np.testing.assert_array_equal(policy.reset(lam), 20.0 * jnp.eye(3))
    assert radp.learning.NoCovarianceReset.has_events is False


def _full_covariances(count, n, seed):
    a = jr.normal(jr.key(seed), (count, n, n))
    return a @ jnp.swapaxes(a, 1, 2) / n + 0.5 * jnp.eye(n)


@pytest.mark.parametrize(
    "name, overrides, options",
    [
        ("arm_rise", (), {}),
        ("arm_rise_printed", (), {"a1_22": 10.6, "actor_factor": 0.5}),
        (
            "arm_rise",
            ("error_system.a1=[[15.6, 12.0], [9.0, 10.4]]",),
            {"a1": [[15.6, 12.0], [9.0, 10.4]]},
        ),
    ],
    ids=["resolved", "printed", "nonsymmetric_a1"],
)
def test_learning_laws_match_the_independent_implementation(name, overrides, options):
    """Policy (3.21), critic (3.23), covariance (3.24) and actor (3.26) at random states with
    `Wc != Wa` and a full covariance, so that every term of every law is exercised."""
    loop = _arm.loop(name, *overrides)
    count = 6
    e1, s, q_ref = random_augmented_states(count, seed=11)
    keys = jr.split(jr.key(12), 2)
    wc, wa = jr.normal(keys[0], (count, 8)), jr.normal(keys[1], (count, 8))
    lam = _full_covariances(count, 8, seed=13)
    reference = ref.arm_loop(**options)
    for i in range(count):
        signals = _arm.signals_at(loop, e1[i], s[i], q_ref[i])
        state = learning.ActorCriticState(
            critic_weights=wc[i], actor_weights=wa[i], covariance=lam[i]
        )
        out = loop.learner(signals, state)
        x = np.concatenate([e1[i], s[i], q_ref[i]])
        u, d_wc, d_wa, d_lam, delta = reference.learning_laws(
            x, np.asarray(wc[i]), np.asarray(wa[i]), np.asarray(lam[i])
        )
        np.testing.assert_allclose(out.control, u, rtol=1e-11, atol=1e-11)
        np.testing.assert_allclose(out.bellman_error, delta, rtol=1e-11, atol=1e-11)
        derivative = out.state_derivative
        for ours, theirs in (
            (derivative.critic_weights, d_wc),
            (derivative.actor_weights, d_wa),
            (derivative.covariance, d_lam),
        ):
            scale = np.max(np.abs(theirs))
            np.testing.assert_allclose(ours, theirs, rtol=1e-10, atol=1e-12 * scale)


def test_quadratic_basis_lists_the_monomials_row_by_row():
    basis = learning.QuadraticBasis(dim=3)
    x = jnp.array([2.0, -3.0, 5.0, 7.0])  # the last component is not in the basis
    expected = [4.0, -6.0, 10.0, 9.0, -15.0, 25.0]
    assert basis.size == 6
    np.testing.assert_array_equal(basis(x), expected)
    jacobian = np.zeros((6, 4))
    for row, (i, j) in enumerate([(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]):
        jacobian[row, i] += x[j]
        jacobian[row, j] += x[i]
    np.testing.assert_array_equal(basis.jacobian(x), jacobian)


# --- The laws away from the shipped values (v = 1, c = 1/2, k = 1, Q_on = all or e1 and s) -----


def _quadratic_jacobian(x):
    rows, cols = np.triu_indices(len(x))
    jacobian = np.zeros((len(rows), len(x)))
    for k, (i, j) in enumerate(zip(rows, cols, strict=True)):
        jacobian[k, i] += x[j]
        jacobian[k, j] += x[i]
    return jacobian


def test_the_actor_critic_laws_at_every_gain_away_from_its_special_value():
    """(3.21)-(3.26) in NumPy with `v = 2.5`, `c = 0.8`, `k = 0.7`, `kc = 3`, `ka1 = 0.7`,
    `ka2 = 0.3`, dense `Q` and `R`, `Q` on a later block of `X` only, `Wc != Wa` and a full
    covariance: each gain enters where it should (at `v = 1` or `c = 1/2` a misplaced one
    would not show)."""
    rng = np.random.default_rng(17)
    q = _nondegenerate.asymmetric(3, seed=51)
    q = q @ q.T + np.eye(3)
    r = np.array([[1.5, 0.4], [0.4, 0.8]])
    gains = dict(kc=3.0, normaliser=2.5, ka1=0.7, ka2=0.3, actor_factor=0.7, cost_weight=0.8)
    learner = learning.ActorCritic(
        basis=learning.QuadraticBasis(5),
        Q=q,
        R=r,
        critic_weights0=jnp.zeros(15),
        actor_weights0=jnp.zeros(15),
        covariance0=jnp.ones(15),
        Q_on=["b"],
        **gains,
    )
    x, a, b = rng.normal(size=5), rng.normal(size=5), rng.normal(size=(5, 2))
    signals = radp.error_systems.ErrorSignals(
        state=jnp.asarray(x),
        drift=jnp.asarray(a),
        input_matrix=jnp.asarray(b),
        disturbance_matrix=jnp.asarray(b),
        tracking_error=jnp.zeros(2),
        feedback=jnp.zeros(2),
        feedforward=jnp.zeros(2),
        input_map=jnp.eye(2),
        state_blocks=(("a", 0, 2), ("b", 2, 5)),
    )
    wc, wa = rng.normal(size=15), rng.normal(size=15)
    lam = np.asarray(_full_covariances(1, 15, seed=19)[0])
    state = learning.ActorCriticState(jnp.asarray(wc), jnp.asarray(wa), jnp.asarray(lam))
    out = eqx.filter_jit(learner)(signals, state)
    dpsi = _quadratic_jacobian(x)
    u = -0.7 * np.linalg.solve(r, b.T @ dpsi.T @ wa)
    sigma = dpsi @ (a + b @ u)
    delta = wc @ sigma + 0.8 * (x[2:] @ q @ x[2:] + u @ r @ u)
    gain = 3.0 / (1 + 2.5 * sigma @ lam @ sigma)
    metric = dpsi @ b @ np.linalg.solve(r, b.T @ dpsi.T)
    d_actor = -0.7 / np.sqrt(1 + sigma @ sigma) * metric @ (wa - wc) * delta - 0.3 * (wa - wc)
    np.testing.assert_allclose(out.control, u, rtol=1e-12)
    np.testing.assert_allclose(out.bellman_error, delta, rtol=1e-12)
    derivative = out.state_derivative
    np.testing.assert_allclose(derivative.critic_weights, -gain * lam @ sigma * delta, rtol=1e-11)
    np.testing.assert_allclose(
        derivative.covariance, -gain * np.outer(lam @ sigma, lam @ sigma), rtol=1e-11, atol=1e-14
    )
    np.testing.assert_allclose(derivative.actor_weights, d_actor, rtol=1e-11, atol=1e-14)


def test_the_initial_state_is_the_initial_weights_and_covariance():
    options = dict(basis=learning.QuadraticBasis(2), Q=jnp.eye(2), R=jnp.eye(1), kc=1.0,
                   normaliser=1.0, ka1=0.1, ka2=0.1, actor_factor=1.0, cost_weight=0.5)  # fmt: skip
    full = np.array([[3.0, 0.5, -0.2], [0.5, 2.0, 0.1], [-0.2, 0.1, 1.0]])
    for covariance0, expected in (([4.0, 5.0, 6.0], np.diag([4.0, 5.0, 6.0])), (full, full)):
        learner = learning.ActorCritic(
            **options,
            critic_weights0=jnp.array([0.1, -0.2, 0.3]),
            actor_weights0=jnp.array([0.7, 0.8, -0.9]),
            covariance0=covariance0,
        )
        state = learner.init()
        np.testing.assert_array_equal(state.critic_weights, [0.1, -0.2, 0.3])
        np.testing.assert_array_equal(state.actor_weights, [0.7, 0.8, -0.9])
        np.testing.assert_array_equal(state.covariance, expected)


def test_a_polynomial_basis_of_one_degree_is_its_monomials_of_that_degree():
    # min_degree = degree is allowed ("at most degree"): x0^2, x0 x1, x1^2 only.
    basis = learning.PolynomialBasis(variables=(0, 1), degree=2, min_degree=2)
    x = jnp.array([2.0, 3.0])
    np.testing.assert_array_equal(basis(x), [4.0, 6.0, 9.0])
