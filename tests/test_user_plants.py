"""A user's Euler-Lagrange plant from plain functions: `EulerLagrangeSystem`."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import robust_adp as radp
from robust_adp import plants
from robust_adp._leaf_path import leaf_path
from robust_adp.app.config import ConfigError
from robust_adp.app.observables import plant_observables

from . import _arm, _nondegenerate, _user_plants
from . import scipy_reference as ref

ZETA = jnp.array([5.0, 1.0, 1.0, 1.2, 9.81])
RNG = np.random.default_rng(3)


def _user_arm(**fields):
    return plants.EulerLagrangeSystem(
        dimension=2,
        M=_user_plants.arm_mass_matrix,
        G=_user_plants.arm_gravity,
        parameters={"zeta": ZETA},
        **fields,
    )


def test_coriolis_from_christoffel_symbols_is_the_arms_closed_form():
    """C derived from M by autodiff equals the arm's printed C (3.31)."""
    user, arm = _user_arm(), plants.TwoLinkArm(zeta=ZETA)
    for _ in range(5):
        q, dq = RNG.normal(size=2), RNG.normal(size=2)
        np.testing.assert_allclose(
            user.coriolis_matrix(q, dq), arm.coriolis_matrix(q, dq), rtol=1e-13, atol=1e-13
        )


def test_christoffel_coriolis_makes_m_dot_minus_2c_skew_for_three_links():
    p = {"m": jnp.array([1.0, 0.8, 0.5]), "l": jnp.array([1.0, 0.7, 0.4])}
    user = plants.EulerLagrangeSystem(
        dimension=3, M=_user_plants.three_link_mass_matrix, parameters=p
    )
    for _ in range(5):
        q, dq = RNG.normal(size=3), RNG.normal(size=3)
        m_dot = jax.jvp(user.mass_matrix, (jnp.asarray(q),), (jnp.asarray(dq),))[1]
        skew = m_dot - 2 * user.coriolis_matrix(q, dq)
        np.testing.assert_allclose(skew, -skew.T, atol=1e-12)
        assert np.max(np.abs(skew)) > 1e-3  # not trivially zero


def test_the_arm_written_as_a_user_plant_runs_the_thesis_loop_identically():
    """The arm study with its plant (and model) replaced by the same arm from functions: the
    closed loop is the same, so on the same fixed steps the trajectories agree to rounding."""
    loop = _arm.loop("arm_rise")
    user = _user_arm()
    swapped = radp.ClosedLoop(
        **{f: getattr(loop, f) for f in ("reference", "error_system", "initial", "disturbance",
                                         "controller", "learner", "observer", "probing")},
        plant=user,
        model=user,
    )  # fmt: skip
    # Fixed steps: adaptive steps would turn rounding differences into solver-error ones.
    options = dict(_arm.solver(adaptive=False, dt=1e-3), sample_dt=0.01, output_dt=0.1)

    def final(loop_):
        leaves = jax.tree.leaves(_arm.simulate(loop_, 0.5, **options).final_state)
        return np.concatenate([np.ravel(x) for x in leaves])

    def gap(a, b):
        return np.max(np.abs(a - b) / np.abs(b))

    theirs = final(loop)
    # The loop's high gains amplify rounding: the same loop started 1e-15 (relative) away
    # ends this far from it, the scale that two ways of writing the same arithmetic differ by.
    rounding = gap(
        final(eqx.tree_at(lambda l: l.initial.q, loop, loop.initial.q * (1 + 1e-15))), theirs
    )
    assert gap(final(swapped), theirs) <= 10 * rounding, (gap(final(swapped), theirs), rounding)
    assert rounding < 1e-8


def test_parameters_are_leaves_a_sweep_and_a_gradient_see():
    user = _user_arm()
    path = leaf_path(user, "parameters.zeta.3")
    assert float(path.get(user)) == 1.2
    moved = path.set(user, 2.0)
    q = jnp.array([0.3, -0.2])
    assert float(moved.gravity(q)[0] - user.gravity(q)[0]) == pytest.approx(
        0.8 * np.cos(0.3), rel=1e-12
    )
    grad = jax.grad(lambda z: path.set(user, z).gravity(q)[0])(1.2)
    assert float(grad) == pytest.approx(np.cos(0.3), rel=1e-12)
    with pytest.raises(ValueError, match="parameters has no entry 'mass'"):
        leaf_path(user, "parameters.mass")


@pytest.mark.parametrize(
    "fields, message",
    [
        (dict(dimension=0), "dimension: must be a positive integer"),
        (dict(dimension=3), "M: failed on q of shape \\(3,\\)|M: must return shape \\(3, 3\\)"),
        (dict(G=lambda q, p: jnp.zeros(3)), "G: must return shape \\(2,\\), got \\(3,\\)"),
        (dict(F="friction"), "F: must be a function"),
    ],
    ids=["dimension-zero", "wrong-dimension", "gravity-shape", "friction-not-a-function"],
)
def test_bad_user_plants_are_refused(fields, message):
    args = dict(dimension=2, M=_user_plants.arm_mass_matrix, G=_user_plants.arm_gravity,
                parameters={"zeta": ZETA}) | fields  # fmt: skip
    with pytest.raises(ValueError, match=message):
        plants.EulerLagrangeSystem(**args)


def test_a_config_names_the_functions_by_import_path(configs_dir):
    plant = (
        "plant={kind='euler_lagrange', dimension=2, M='tests._user_plants:arm_mass_matrix', "
        "G='tests._user_plants:arm_gravity', parameters={zeta=[5.0, 1.0, 1.0, 1.2, 9.81]}}"
    )
    from robust_adp.app.config import load_config

    loop = load_config(configs_dir / "arm_rise.toml", [plant, "model=" + plant[6:]]).loop
    assert isinstance(loop.plant, plants.EulerLagrangeSystem)
    np.testing.assert_array_equal(loop.plant.parameters["zeta"], ZETA)
    with pytest.raises(ConfigError, match="^plant.M: must name a function as 'module:function'"):
        load_config(
            configs_dir / "arm_rise.toml",
            [plant.replace("'tests._user_plants:arm_mass_matrix'", "3")],
        )


# --- A user plant with its own C, G and F, at q != q' -----------------------------------------


def test_a_users_own_c_g_and_f_are_called_with_the_right_arguments():
    """`C(q, q')`, `G(q)` and `F(q')` of the user's functions at `q != q'`: each equals the
    independent arm matrices there (a `C(q', q)` or `F(q)` would not)."""
    user = _nondegenerate.user_arm()
    q, dq = np.asarray(_nondegenerate.STATE.q), np.asarray(_nondegenerate.STATE.dq)
    zeta = _nondegenerate.ZETA
    np.testing.assert_allclose(user.mass_matrix(q), ref.arm_M(q, zeta), rtol=1e-14)
    np.testing.assert_allclose(user.coriolis_matrix(q, dq), ref.arm_C(q, dq, zeta), rtol=1e-14)
    np.testing.assert_allclose(user.gravity(q), ref.arm_G(q, zeta), rtol=1e-14)
    friction = np.asarray(_nondegenerate.FRICTION["b"]) * dq + _nondegenerate.FRICTION["c"]
    np.testing.assert_allclose(user.friction(dq), friction, rtol=1e-14)


def test_a_users_own_c_drives_the_vector_field():
    """`q'' = M^-1 (tau - C(q, q') q' - G(q) - F(q') - d)` (3.1) with the user's `C`, a
    friction offset and a disturbance, against NumPy."""
    user = _nondegenerate.user_arm(zeta=_nondegenerate.PLANT_ZETA)
    state = _nondegenerate.STATE
    tau, d = np.array([3.5, -2.0]), np.array([0.6, 1.7])
    out = user.vector_field(state, jnp.asarray(tau), jnp.asarray(d))
    expected = _nondegenerate.user_arm_acceleration(
        state.q, state.dq, tau, d, zeta=_nondegenerate.PLANT_ZETA
    )
    np.testing.assert_allclose(out.dq, expected, rtol=1e-12)
    np.testing.assert_array_equal(out.q, state.dq)


def test_a_users_own_c_replaces_the_christoffel_one():
    """Given, `C` is the user's: a `C` that differs from the Christoffel one by a skew term
    (still physical) is what the plant returns."""

    def coriolis_plus_skew(q, dq, p):
        return _nondegenerate.arm_coriolis(q, dq, p) + jnp.array([[0.0, dq[0]], [-dq[0], 0.0]])

    user = _nondegenerate.user_arm(C=coriolis_plus_skew)
    q, dq = np.asarray(_nondegenerate.STATE.q), np.asarray(_nondegenerate.STATE.dq)
    expected = ref.arm_C(q, dq, _nondegenerate.ZETA) + np.array([[0.0, dq[0]], [-dq[0], 0.0]])
    np.testing.assert_allclose(user.coriolis_matrix(q, dq), expected, rtol=1e-14)
    derived = _nondegenerate.user_arm(C=None)
    np.testing.assert_allclose(
        derived.coriolis_matrix(q, dq), ref.arm_C(q, dq, _nondegenerate.ZETA), rtol=1e-13
    )


def test_labels_and_units_name_the_coordinates_and_their_forces():
    user = plants.EulerLagrangeSystem(
        dimension=2,
        M=_nondegenerate.arm_mass_matrix,
        parameters={"zeta": _nondegenerate.ZETA},
        labels=["shoulder", "slider"],
        units=["rad", "m"],
    )
    observables = plant_observables(user)
    assert observables["state.q"].channel_labels(2) == ("shoulder", "slider")
    assert observables["state.q"].channel_units(2) == ("rad", "m")
    assert observables["input"].channel_units(2) == ("N m", "N")
    assert observables["state.dq"].channel_units(2) == ("rad/s", "m/s")
