"""Chapter 4, the surface vessel: plant, kinematic error system, NDO, covariance resetting, and
the whole closed loop against the independent SciPy implementation.

Expected values come from closed forms or from ``scipy_reference`` (plain NumPy, no autodiff),
never from this package's own output.

Compilation dominates the run time (about 10 s per distinct (loop structure, t1, output_dt,
solver settings)), so every simulation goes through one of six cached runs:

- the two shipped configs at their full length (sim.t1) at the shipped tolerances and at
  tolerances ten times tighter (4 compilations; convergence, RMSE, resets);
- 3 s of each config at rtol = atol = 1e-10, states every 1 ms (2 compilations; SciPy
  cross-check, finite differences, and the constant-disturbance NDO runs, which only change
  array leaves of the loop and so reuse the NDO compilation).
"""

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.linalg import expm

import robust_adp as radp
from robust_adp import metrics, observers, plants
from robust_adp.app.config import load_config

from . import _arm
from . import scipy_reference as ref
from .conftest import CONFIGS

NO_NDO, NDO = "vessel_no_ndo", "vessel_ndo"
TIGHT = _arm.solver(solver="tsit5", rtol=1e-10, atol=1e-10)
SHORT_T1 = 3.0
SHORT_DT = 1e-3  # states of the short runs every 1 ms, the metric-sample grid
FULL_DT = 1e-2  # states of the full-length runs every 10 ms
RESET_T1 = 12.0  # horizon of the reset comparison
RMSE_T1 = 10.0  # horizon of the RMSE cross-check
B_ETA = 0.5
PHI0, PHI1 = 20.0, 12.0
M = ref.V_M

# One jit for every test: loops of the same structure share the compiled function.
simulate = eqx.filter_jit(radp.simulate)


@functools.cache
def config(name: str):
    return load_config(CONFIGS / f"{name}.toml", [])


def loop(name: str) -> radp.ClosedLoop:
    return config(name).loop


@functools.cache
def full_run(name: str, tighten: float = 1.0) -> radp.Trajectory:
    """The shipped config over its full length, tolerances divided by `tighten`."""
    sim = config(name).sim
    options = _arm.solver(solver=sim.solver, rtol=sim.rtol / tighten, atol=sim.atol / tighten)
    traj = simulate(loop(name), sim.t1, **options, output_dt=FULL_DT)
    assert bool(traj.ok)
    return traj


def short_run_of(loop_: radp.ClosedLoop) -> radp.Trajectory:
    traj = simulate(loop_, SHORT_T1, **TIGHT, output_dt=SHORT_DT)
    assert bool(traj.ok)
    return traj


@functools.cache
def short_run(name: str) -> radp.Trajectory:
    return short_run_of(loop(name))


@functools.cache
def reference_run(ndo: bool, t1: float, tol: float = 1e-10) -> dict:
    """The SciPy loop on [0, t1] every 1 ms, DOP853 at rtol = atol = tol.

    With the NDO the loop is stiff (observer poles at -1950) and Radau takes fewer steps,
    but its 180 x 180 LU goes through multithreaded BLAS, which slows it
    about tenfold when the cores are shared (10 s of loop: 6 s alone, 55 s beside another
    job); DOP853 at its stability limit needs no LU (10 s of loop: 10-14 s either way). Its
    Delta_hat is poorer, though (below)."""
    t_eval = np.arange(int(round(t1 / 1e-3)) + 1) * 1e-3
    return ref.vessel_closed_loop(t_eval, ndo=ndo, method="DOP853", rtol=tol, atol=tol)


def central_difference(f, h):
    """Fourth-order five-point derivative of the rows of `f` (two rows lost at each end)."""
    return (f[:-4] - 8 * f[1:-3] + 8 * f[3:-1] - f[4:]) / (12 * h)


def smooth_stencils(*velocities):
    """Rows where the five-point stencil sees no sign change of any component of the given
    velocity samples: the damping has |u|, |v|, |r|, so nu' has kinks there."""
    kinks = np.zeros(len(velocities[0]) - 1, dtype=bool)
    for v in velocities:
        kinks |= np.any(np.sign(v[1:]) != np.sign(v[:-1]), axis=1)
    # The stencil centred on row i (of the trimmed output, i + 2 of the input) spans i..i + 4.
    windows = np.lib.stride_tricks.sliding_window_view(kinks, 4)
    return ~np.any(windows, axis=1)


def vessel_state(x):
    return plants.VesselState(eta=jnp.asarray(x[0:3]), nu=jnp.asarray(x[3:6]))


def constant_disturbance(loop_: radp.ClosedLoop, value) -> radp.ClosedLoop:
    """`Delta = value` by zeroing the frequencies and the velocity term of (4.27): only array
    leaves change, so the loop keeps its structure (and its compiled simulate)."""
    d = loop_.disturbance
    return eqx.tree_at(
        lambda l: (
            l.disturbance.amplitude,
            l.disturbance.frequency,
            l.disturbance.phase,
            l.disturbance.velocity_gain,
        ),
        loop_,
        (
            jnp.asarray(value, dtype=d.amplitude.dtype),
            jnp.zeros_like(d.frequency),
            jnp.full_like(d.phase, np.pi / 2),
            jnp.zeros_like(d.velocity_gain),
        ),
    )


# A second NDO design: P = 50 A M e_nu with A symmetric positive definite and not diagonal,
# so H = dP/dX G_d = 50 A M M^-1 = 50 A.
SECOND_SCALE = 50.0
SECOND_A = np.array([[2.0, 0.5, 0.0], [0.5, 1.0, 0.3], [0.0, 0.3, 4.0]])


def with_gain(loop_: radp.ClosedLoop, scale: float, matrix) -> radp.ClosedLoop:
    return eqx.tree_at(
        lambda l: (l.observer.gain.scale, l.observer.gain.matrix),
        loop_,
        (jnp.asarray(scale), jnp.asarray(matrix)),
    )


# --------------------------------------------------------------------------------------------
# 1. Plant
# --------------------------------------------------------------------------------------------


def test_rotation_is_a_rotation():
    rng = np.random.default_rng(0)
    for psi in rng.uniform(-10.0, 10.0, size=20):
        r = np.asarray(plants.rotation(jnp.asarray(psi)))
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-14)
        assert np.linalg.det(r) == pytest.approx(1.0, abs=1e-14)
        np.testing.assert_allclose(r, ref.vessel_R(psi), atol=1e-15)


def test_vessel_matrices_match_independent_implementation():
    plant = loop(NO_NDO).plant
    np.testing.assert_array_equal(plant.mass_matrix(), ref.V_M)
    rng = np.random.default_rng(1)
    # Both signs of every velocity: the damping depends on |u|, |v|, |r|.
    for nu in rng.normal(scale=2.0, size=(30, 3)):
        c = np.asarray(plant.coriolis_matrix(jnp.asarray(nu)))
        np.testing.assert_allclose(c, ref.vessel_C(nu), rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(
            plant.damping_matrix(jnp.asarray(nu)), ref.vessel_D(nu), rtol=1e-14, atol=1e-14
        )
        np.testing.assert_allclose(
            plant.hydrodynamic_forces(jnp.asarray(nu)), ref.vessel_f(nu), rtol=1e-13, atol=1e-12
        )
        # C(nu) is skew-symmetric, so the Coriolis forces do no work: nu' C(nu) nu = 0.
        np.testing.assert_allclose(c + c.T, 0.0, atol=1e-14)
        assert abs(nu @ c @ nu) < 1e-12


def test_plant_vector_field_is_the_equation_of_motion():
    plant = loop(NO_NDO).plant
    rng = np.random.default_rng(2)
    eta, nu, tau, delta = rng.normal(size=(4, 3)) * [[3.0], [2.0], [50.0], [20.0]]
    out = plant.vector_field(vessel_state(np.concatenate([eta, nu])), tau, delta)
    np.testing.assert_allclose(out.eta, ref.vessel_R(eta[2]) @ nu, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(M @ out.nu, tau + delta - ref.vessel_f(nu), rtol=1e-12, atol=1e-11)


# --------------------------------------------------------------------------------------------
# 2-3. Kinematic error system
# --------------------------------------------------------------------------------------------


def _along_short_run(name: str):
    traj = short_run(name)
    eta = np.asarray(traj.states.plant.eta)
    nu = np.asarray(traj.states.plant.nu)
    eta_d = np.asarray(traj.states.reference)
    lp = loop(name)
    errors = jax.vmap(lambda s, z: lp.error_system(lp.model, s, lp.reference, z))(
        traj.states.plant, traj.states.reference
    )
    return traj, eta, nu, eta_d, errors


def test_desired_velocity_derivative_along_a_trajectory():
    """`nu_d'` (the JVP inside the error system, recovered from the feed-forward
    `tau_ff = M nu_d' + f(nu_d)`) equals the hand-written chain rule of the SciPy reference and a
    central difference of `nu_d(eta(t), eta_d(t))` along 2 s of the no-NDO loop."""
    traj, eta, nu, eta_d, errors = _along_short_run(NO_NDO)
    keep = np.asarray(traj.ts) <= 2.0 + 1e-12
    eta, nu, eta_d = eta[keep], nu[keep], eta_d[keep]
    nu_d = nu - np.asarray(errors.feedback)[keep]
    tau_ff = np.asarray(errors.feedforward)[keep]
    nu_d_dot = np.linalg.solve(M, (tau_ff - np.array([ref.vessel_f(v) for v in nu_d])).T).T
    # The kinematic law itself, against the reference.
    expected_nu_d = np.array(
        [ref.vessel_nu_d(*args, B_ETA) for args in zip(eta, eta_d, strict=True)]
    )
    np.testing.assert_allclose(nu_d, expected_nu_d, rtol=1e-12, atol=1e-12)
    chain_rule = np.array(
        [ref.vessel_nu_d_dot(*args, B_ETA) for args in zip(eta, nu, eta_d, strict=True)]
    )
    np.testing.assert_allclose(nu_d_dot, chain_rule, rtol=1e-10, atol=1e-10)
    # Five-point difference on the 1 ms grid (truncation h^4/30 |nu_d^(5)|).
    # Stencils across a kink (a sign change of nu or nu_d) are off by ~1e-5.
    fd = central_difference(expected_nu_d, SHORT_DT)
    smooth = smooth_stencils(nu, nu_d)
    assert smooth.mean() > 0.95
    np.testing.assert_allclose(nu_d_dot[2:-2][smooth], fd[smooth], rtol=1e-6, atol=1e-6)
    # The chain rule matters: dropping psi' dR^T/dpsi w (a plausible bug) is far off.
    assert np.max(np.abs(nu_d_dot)) > 0.1


def test_kinematic_error_dynamics_along_a_trajectory():
    """`e_eta' = R(psi) e_nu - b_eta e_eta` (4.10): central differences of the 1 ms metric
    samples of `e_eta` against the formula on the state grid (the same 1 ms grid)."""
    traj, eta, nu, eta_d, errors = _along_short_run(NO_NDO)
    np.testing.assert_allclose(traj.sample_ts, traj.ts, atol=1e-12)
    e_eta = np.asarray(traj.tracking_error)
    np.testing.assert_allclose(e_eta, eta - eta_d, rtol=1e-9, atol=1e-9)
    e_nu = np.asarray(errors.feedback)
    formula = (
        np.array([ref.vessel_R(p) @ en for p, en in zip(eta[:, 2], e_nu, strict=True)])
        - B_ETA * e_eta
    )
    # Five-point difference (truncation h^4/30 |e_eta^(5)|; a plain central difference is off
    # by h^2/6 |e_eta'''| ~ 7e-5 in the first milliseconds).
    # Stencils across a kink of nu' (a sign change of nu or nu_d) are excluded.
    fd = central_difference(e_eta, SHORT_DT)
    smooth = smooth_stencils(nu, nu - e_nu)
    assert smooth.mean() > 0.95
    np.testing.assert_allclose(formula[2:-2][smooth], fd[smooth], rtol=1e-6, atol=1e-6)


def test_error_system_reproduces_the_plant_exactly_at_random_states():
    """`X' = F(X) + G_u (u + Delta)` for `X = [e_nu, e_eta, eta_d]` (4.15)-(4.16), where `X'`
    is the time derivative of `X(eta, nu, eta_d)` along the plant driven by
    `tau = tau_ff + u` and disturbed by `Delta`: once by a JVP through the package's `X` and
    plant vector field, once by hand with the reference's formulas."""
    lp = loop(NO_NDO)
    es, model, reference = lp.error_system, lp.model, lp.reference
    rng = np.random.default_rng(3)

    def x_of(eta, nu, eta_d):
        return es(model, plants.VesselState(eta, nu), reference, eta_d).state

    for _ in range(20):
        eta = rng.normal(size=3) * [5.0, 5.0, 2.0]
        nu = rng.normal(size=3) * 2.0
        eta_d = rng.normal(size=3) * [10.0, 10.0, 2.0]
        u, delta = rng.normal(size=(2, 3)) * 30.0
        sig = es(model, vessel_state(np.concatenate([eta, nu])), reference, jnp.asarray(eta_d))
        model_rate = np.asarray(sig.drift + sig.input_matrix @ (u + delta))

        plant_rate = lp.plant.vector_field(
            vessel_state(np.concatenate([eta, nu])), sig.feedforward + u, jnp.asarray(delta)
        )
        _, x_dot = jax.jvp(
            x_of,
            (jnp.asarray(eta), jnp.asarray(nu), jnp.asarray(eta_d)),
            (plant_rate.eta, plant_rate.nu, reference.vector_field(jnp.asarray(eta_d))),
        )
        np.testing.assert_allclose(model_rate, x_dot, rtol=1e-11, atol=1e-10)

        # By hand: tau_ff = M nu_d' + f(nu_d); e_nu' = nu' - nu_d', e_eta' = R nu - h_d.
        hd = ref.vessel_hd(eta_d)
        nu_d = ref.vessel_nu_d(eta, eta_d, B_ETA)
        nu_d_dot = ref.vessel_nu_d_dot(eta, nu, eta_d, B_ETA)
        tau = M @ nu_d_dot + ref.vessel_f(nu_d) + u
        nu_dot = np.linalg.solve(M, tau + delta - ref.vessel_f(nu))
        x_dot_ref = np.concatenate([nu_dot - nu_d_dot, ref.vessel_R(eta[2]) @ nu - hd, hd])
        np.testing.assert_allclose(model_rate, x_dot_ref, rtol=1e-11, atol=1e-10)
        x = np.concatenate([nu - nu_d, eta - eta_d, eta_d])
        np.testing.assert_allclose(sig.state, x, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(sig.drift, ref.vessel_F(x, B_ETA), rtol=1e-11, atol=1e-11)
        np.testing.assert_allclose(sig.input_matrix, ref.vessel_Gu(), rtol=1e-14, atol=1e-15)
        np.testing.assert_array_equal(sig.disturbance_matrix, sig.input_matrix)


# --------------------------------------------------------------------------------------------
# 4-5. Nonlinear disturbance observer
# --------------------------------------------------------------------------------------------


def _initial_signals(loop_):
    s0 = loop_.init()
    return loop_.error_system(loop_.model, s0.plant, loop_.reference, s0.reference)


def test_observer_gain_matrix_of_the_thesis_and_of_a_second_design():
    lp = loop(NDO)
    signals = _initial_signals(lp)
    # (4.31): L = diag(5, 3, 2) M, so H = 390 L M^-1 = 390 diag(5, 3, 2).
    np.testing.assert_allclose(lp.observer.gain.matrix, np.diag([5.0, 3.0, 2.0]) @ M, rtol=1e-14)
    h = np.asarray(lp.observer.gain_matrix(signals))
    np.testing.assert_allclose(h, 390.0 * np.diag([5.0, 3.0, 2.0]), rtol=1e-12, atol=1e-10)
    np.testing.assert_allclose(np.linalg.eigvalsh(h), [780.0, 1170.0, 1950.0], rtol=1e-12)

    second = observers.NonlinearDisturbanceObserver(
        gain=observers.LinearObserverGain(SECOND_SCALE, SECOND_A @ M, start=0),
        initial_estimate=jnp.zeros(3),
    )
    h2 = np.asarray(second.gain_matrix(signals))
    np.testing.assert_allclose(h2, SECOND_SCALE * SECOND_A, rtol=1e-12, atol=1e-10)
    assert np.min(np.linalg.eigvalsh(0.5 * (h2 + h2.T))) > 0
    # H is constant: the same at another state.
    other = _initial_signals(constant_disturbance(lp, [1.0, 2.0, 3.0]))
    other = eqx.tree_at(lambda s: s.state, other, other.state + 1.7)
    np.testing.assert_allclose(second.gain_matrix(other), h2, rtol=1e-14)
    # And Delta_hat = y + P(X): the estimate at the initial state is the initial estimate.
    np.testing.assert_allclose(
        second.estimate(signals, second.init(signals)), np.zeros(3), atol=1e-9
    )


# The estimate is a cancellation Delta_hat = y + P(X) with |y| ~ |P| ~ 1e5 at the start (P is
# 390 L e_nu, e_nu(0) ~ [1, 4.5, 3]): the step-size controller bounds y's error by about
# rtol |y| per step, so at rtol = 1e-10 the estimate carries an integration floor of about
# 1e-4 (measured 6e-5), far above roundoff. The design with 50 A M has |P| ~ 1e3 and a floor
# of about 1e-6 (measured 4e-7).
@pytest.mark.slow
@pytest.mark.ci
@pytest.mark.parametrize(
    "scale, matrix, floor",
    [(390.0, np.diag([5.0, 3.0, 2.0]) @ M, 5e-4), (SECOND_SCALE, SECOND_A @ M, 1e-5)],
    ids=["thesis_P", "second_P"],
)
def test_observer_error_decays_exponentially_for_a_constant_disturbance(scale, matrix, floor):
    """Theorem 2.2: for constant `Delta`, `e = Delta - Delta_hat` obeys `e' = -H e`, so
    `|e(t)| <= |e(0)| exp(-lambda_min(H) t)` (H symmetric here); in fact `e = expm(-H t) e(0)`."""
    value = np.array([40.0, -25.0, 10.0])
    lp = with_gain(constant_disturbance(loop(NDO), value), scale, matrix)
    traj = short_run_of(lp)
    signals = jax.vmap(lp.signals)(traj.ts[:3], jax.tree.map(lambda x: x[:3], traj.states))
    np.testing.assert_allclose(signals.disturbance, np.tile(value, (3, 1)), rtol=1e-14)
    h = scale * matrix @ np.linalg.inv(M)  # closed form dP/dX G_d = scale L M^-1
    lam_min, lam_max = np.linalg.eigvalsh(0.5 * (h + h.T))[[0, -1]]
    window = np.asarray(traj.sample_ts) <= 0.05 + 1e-12
    ts = np.asarray(traj.sample_ts)[window]
    err = np.asarray(traj.estimation_error)[window]
    np.testing.assert_allclose(err[0], value, rtol=1e-12)  # Delta_hat(0) = 0
    norm = np.linalg.norm(err, axis=1)
    upper = norm[0] * np.exp(-lam_min * ts)
    lower = norm[0] * np.exp(-lam_max * ts)
    # Only meaningful while the bound is above the integration floor.
    assert np.sum(upper > 20 * floor) >= 10
    assert np.all(norm <= 1.05 * upper + floor)
    assert np.all(norm >= 0.95 * lower - floor)
    exact = np.array([expm(-h * t) @ value for t in ts])
    np.testing.assert_allclose(err, exact, rtol=0, atol=floor)


# --------------------------------------------------------------------------------------------
# 6. Covariance resetting
# --------------------------------------------------------------------------------------------


def test_covariance_resets_match_the_reference_and_restart_at_phi0():
    """Resets over 12 s of the no-NDO loop: the same count and times as solve_ivp's own event
    location (DOP853), lam stays between phi1 I and phi0 I, and right after each reset lam is
    near phi0 I: |lam'| <= kc lambda_max(lam) / v = 4 (the update (3.24) is
    lam sigma sigma' lam / (1 + v sigma' lam sigma))."""
    theirs = reference_run(False, RESET_T1)
    traj = full_run(NO_NDO)  # the shipped tolerances
    events = np.asarray(traj.event_times)[: int(traj.num_events)]
    ours_12 = events[events < RESET_T1]
    assert len(theirs["reset_times"]) >= 2  # the check below is not vacuous
    assert len(ours_12) == len(theirs["reset_times"])
    np.testing.assert_allclose(ours_12, theirs["reset_times"], rtol=0, atol=1e-4)

    ts = np.asarray(traj.ts)
    lam = np.asarray(traj.states.learner.covariance)
    eig = np.linalg.eigvalsh(lam)
    assert eig[:, 0].min() > PHI1 - 1e-6
    # lam' is negative semidefinite, so lam <= phi0 I up to the integration error (rtol phi0).
    assert eig[:, -1].max() < PHI0 + 1e-6
    rate = 1.0 * PHI0 / 5.0  # kc phi0 / v
    for t_reset in events:
        after = np.searchsorted(ts, t_reset, side="right")
        before = after - 1
        if after >= len(ts):
            continue
        gap = ts[after] - t_reset
        assert np.linalg.norm(lam[after] - PHI0 * np.eye(12), 2) <= rate * gap + 1e-6
        # Fired at the crossing, not earlier: just before, lambda_min was close to phi1.
        assert eig[before, 0] - PHI1 <= rate * (t_reset - ts[before]) + 1e-6
    # And the covariance itself tracks the reference's through the resets (the reference
    # resets to phi0 I by construction). The shipped 1e-8 tolerances limit this to ~1e-4.
    k = int(round(RESET_T1 / FULL_DT)) + 1
    np.testing.assert_allclose(lam[:k], theirs["lam"][::10][:k], rtol=0, atol=2e-3)


# --------------------------------------------------------------------------------------------
# 7. The whole loop against SciPy
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name, ndo", [(NO_NDO, False), (NDO, True)])
def test_agrees_with_independent_scipy_implementation(name, ndo):
    """3 s of the loop, tsit5 at 1e-10, against solve_ivp (DOP853) every 10 ms.

    Measured differences (ours at 1e-10): without the NDO (theirs at 1e-10) eta 1e-7,
    nu 7e-7, Wc 2e-9, Wa 9e-6, tau 2e-4; Wa's converges with our tolerance (8e-4, 5e-5, 9e-6
    at 1e-8, 1e-9, 1e-10). With the NDO (theirs at 1e-11) eta 2e-8, nu 1e-7, Wc 1e-9,
    Wa 4e-8, Delta_hat 2e-4. Delta_hat = y + P(X) is a cancellation: |y| ~ |P| ~ 1e5 at the
    start, and a solver that keeps y's error near rtol |y| leaves ~1e-4 in the estimate at
    best. (DOP853 at 1e-10, at its stability limit, is off by up to 1.4e-3 against Radau at
    1e-10, hence 1e-11 here; Radau itself at 1e-9 vs 1e-10 differs by 8e-5.)"""
    theirs = reference_run(False, RESET_T1) if not ndo else reference_run(True, SHORT_T1, 1e-11)
    traj = short_run(name)
    every = int(round(0.01 / SHORT_DT))
    states = jax.tree.map(lambda x: x[::every], traj.states)
    ts = traj.ts[::every]
    k = len(ts)
    pick = {key: theirs[key][::10][:k] for key in ("eta", "nu", "Wc", "Wa", "delta_hat", "tau")}
    np.testing.assert_allclose(ts, theirs["t"][::10][:k], atol=1e-12)
    np.testing.assert_allclose(states.plant.eta, pick["eta"], rtol=1e-7, atol=1e-6)
    np.testing.assert_allclose(states.plant.nu, pick["nu"], rtol=1e-6, atol=5e-6)
    np.testing.assert_allclose(states.reference, theirs["eta_d"][::10][:k], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(states.learner.critic_weights, pick["Wc"], rtol=1e-6, atol=2e-8)
    np.testing.assert_allclose(states.learner.actor_weights, pick["Wa"], rtol=1e-5, atol=5e-5)
    signals = jax.vmap(loop(name).signals)(ts, states)
    if ndo:
        np.testing.assert_allclose(signals.disturbance_estimate, pick["delta_hat"], atol=1e-3)
    else:
        np.testing.assert_array_equal(pick["delta_hat"], 0.0)
        np.testing.assert_array_equal(signals.disturbance_estimate, 0.0)
    # tau = u + tau_ff carries the NDO's estimate (with it) or Wa's error amplified (without).
    np.testing.assert_allclose(signals.plant_input, pick["tau"], rtol=1e-5, atol=1e-3)


# --------------------------------------------------------------------------------------------
# 8-9. The shipped configs
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.ci
@pytest.mark.parametrize("name", [NO_NDO, NDO])
def test_shipped_tolerances_are_converged(name):
    """Tightening rtol/atol tenfold changes the final critic weights by < 1e-3 and the RMSE
    (3.44) over the full run by < 0.1 % (measured: weights by <= 2e-7, the RMSE by 1.5e-6
    relative without the NDO and 3e-8 with it; the reset count, 7 and 0, is unchanged)."""
    coarse, fine = full_run(name), full_run(name, 10.0)
    assert int(coarse.num_events) == int(fine.num_events)
    for field in ("critic_weights", "actor_weights"):
        a = getattr(coarse.final_state.learner, field)
        b = getattr(fine.final_state.learner, field)
        assert float(jnp.max(jnp.abs(a - b))) < 1e-3
    a, b = metrics.rmse(coarse.tracking_error), metrics.rmse(fine.tracking_error)
    assert abs(float(a - b)) < 1e-3 * abs(float(b))


@pytest.mark.slow
@pytest.mark.ci
def test_observer_reduces_the_tracking_error():
    """The thesis reports a 66 % RMSE reduction with the NDO (2.38 -> 0.81). Over the shipped
    run length (31.42 s) we measure 2.2824 -> 0.8140 (-64 %). The RMSE over the first 10 s
    (2.4632 and 1.4428) agrees with the SciPy loop's on the same 1 ms samples to 1e-4."""
    without, with_ndo = full_run(NO_NDO), full_run(NDO)
    rmse_without = float(metrics.rmse(without.tracking_error))
    rmse_with = float(metrics.rmse(with_ndo.tracking_error))
    assert rmse_with < 0.5 * rmse_without
    for traj, ndo in ((without, False), (with_ndo, True)):
        theirs = reference_run(ndo, RESET_T1 if not ndo else RMSE_T1)
        n = int(round(RMSE_T1 / 1e-3)) + 1
        np.testing.assert_allclose(traj.sample_ts[:n], theirs["t"][:n], atol=1e-12)
        ours = float(metrics.rmse(traj.tracking_error[:n]))
        expected = float(np.sqrt(np.mean(np.sum(theirs["e_eta"][:n] ** 2, axis=1))))
        assert ours == pytest.approx(expected, rel=1e-4)
