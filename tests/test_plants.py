import jax
import jax.numpy as jnp
import jax.random as jr
import numpy as np
import pytest

from robust_adp import plants

from . import _nondegenerate
from . import scipy_reference as ref

ZETA = (5.0, 1.0, 1.0, 1.2, 9.81)
ARM = plants.TwoLinkArm(zeta=ZETA)


@pytest.fixture(scope="module")
def random_states():
    key_q, key_dq = jr.split(jr.key(0))
    return jr.uniform(key_q, (50, 2), minval=-4, maxval=4), jr.normal(key_dq, (50, 2)) * 3


def test_mass_matrix_symmetric_positive_definite(random_states):
    q, _ = random_states
    m = jax.vmap(ARM.mass_matrix)(q)
    np.testing.assert_allclose(m, jnp.swapaxes(m, 1, 2), atol=0)
    assert float(jnp.min(jnp.linalg.eigvalsh(m))) > 0


def test_skew_symmetry_of_mdot_minus_2c(random_states):
    """`s' (M' - 2C) s = 0` (3.2), with `M'` by a JVP along `q'`."""
    q, dq = random_states
    s = jr.normal(jr.key(1), q.shape)

    def quadratic_form(q, dq, s):
        m_dot = jax.jvp(ARM.mass_matrix, (q,), (dq,))[1]
        return s @ (m_dot - 2 * ARM.coriolis_matrix(q, dq)) @ s

    values = jax.vmap(quadratic_form)(q, dq, s)
    np.testing.assert_allclose(values, 0, atol=1e-12)


def test_matrices_match_independent_implementation(random_states):
    q, dq = random_states
    for qi, dqi in zip(np.asarray(q), np.asarray(dq), strict=True):
        np.testing.assert_allclose(ARM.mass_matrix(qi), ref.arm_M(qi, ZETA), rtol=1e-14)
        np.testing.assert_allclose(
            ARM.coriolis_matrix(qi, dqi), ref.arm_C(qi, dqi, ZETA), rtol=1e-14
        )
        np.testing.assert_allclose(ARM.gravity(qi), ref.arm_G(qi, ZETA), rtol=1e-14)


def test_vector_field_solves_euler_lagrange_equation(random_states):
    q, dq = random_states
    tau = jnp.array([3.0, -2.0])
    d = jnp.array([0.5, 0.1])
    out = ARM.vector_field(plants.MechanicalState(q[0], dq[0]), tau, d)
    residual = (
        ARM.mass_matrix(q[0]) @ out.dq
        + ARM.coriolis_matrix(q[0], dq[0]) @ dq[0]
        + ARM.gravity(q[0])
        + d
        - tau
    )
    np.testing.assert_allclose(residual, 0, atol=1e-12)
    np.testing.assert_array_equal(out.q, dq[0])


def test_viscous_friction_opposes_the_motion(random_states):
    """`M q'' = tau - C q' - G - F(q') - d` with `F = fv * q'`: friction takes power out."""
    arm = plants.TwoLinkArm(zeta=ZETA, viscous_friction=jnp.array([0.7, 1.9]))
    tau, d = jnp.array([3.0, -2.0]), jnp.array([0.5, 0.1])
    q, dq = (np.asarray(x[:5]) for x in random_states)
    for qi, dqi in zip(q, dq, strict=True):
        out = arm.vector_field(plants.MechanicalState(qi, dqi), tau, d)
        expected = np.linalg.solve(
            ref.arm_M(qi, ZETA),
            tau
            - ref.arm_C(qi, dqi, ZETA) @ dqi
            - ref.arm_G(qi, ZETA)
            - np.array([0.7, 1.9]) * dqi
            - d,
        )
        np.testing.assert_allclose(out.dq, expected, rtol=1e-12, atol=1e-12)


# --- A control-affine plant with its own g(x) and a disturbance ------------------------------


def test_a_control_affine_disturbance_enters_through_the_input_matrix():
    """`x' = f(x) + g(x) (u + d)` with a 3 x 2 `g` that depends on `x` and a non-zero `d`."""
    plant = _nondegenerate.AFFINE
    rng = np.random.default_rng(5)
    for _ in range(4):
        x, u, d = rng.normal(size=3), rng.normal(size=2), rng.normal(size=2)
        ours = plant.vector_field(jnp.asarray(x), jnp.asarray(u), jnp.asarray(d))
        np.testing.assert_allclose(ours, _nondegenerate.affine_numpy(x, u, d), rtol=1e-13)
    np.testing.assert_allclose(plant.input_matrix(jnp.asarray(x)).shape, (3, 2))


def test_a_control_affine_plant_checks_its_state_dimension():
    _nondegenerate.AFFINE.check_state(jnp.zeros(3))
    with pytest.raises(ValueError, match=r"initial: must have shape \(3,\), got \(2,\)"):
        _nondegenerate.AFFINE.check_state(jnp.zeros(2))


def test_the_arm_vector_field_at_a_non_diagonal_friction_and_disturbance():
    """The shipped arm with its friction and a disturbance, at `q != q'` (the Euler-Lagrange
    plant's vector field, (3.1), in NumPy)."""
    arm = plants.TwoLinkArm(zeta=_nondegenerate.PLANT_ZETA, viscous_friction=[0.3, 1.1])
    state, tau, d = _nondegenerate.STATE, np.array([4.0, -1.5]), np.array([0.8, -2.4])
    q, dq = np.asarray(state.q), np.asarray(state.dq)
    zeta = _nondegenerate.PLANT_ZETA
    expected = np.linalg.solve(
        ref.arm_M(q, zeta),
        tau - ref.arm_C(q, dq, zeta) @ dq - ref.arm_G(q, zeta) - np.array([0.3, 1.1]) * dq - d,
    )
    out = arm.vector_field(state, jnp.asarray(tau), jnp.asarray(d))
    np.testing.assert_allclose(out.dq, expected, rtol=1e-12)
    np.testing.assert_array_equal(out.q, dq)
