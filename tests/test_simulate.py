import diffrax as dfx
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import robust_adp as radp
from robust_adp import learning, metrics
from robust_adp.engine._simulate import SOLVERS

from . import _arm, _nondegenerate
from . import scipy_reference as ref

TIGHT = _arm.solver(solver="tsit5", rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize(
    "name, options",
    [
        ("arm_rise", {"controller": "rise"}),
        ("arm_tv_rise", {"controller": "tv_rise"}),
        pytest.param(
            "arm_tv_rise_printed",
            {"controller": "tv_rise", "a1_22": 10.6, "actor_factor": 0.5, "alpha_argument": "s"},
            marks=[pytest.mark.slow, pytest.mark.ci],
        ),
    ],
)
def test_agrees_with_independent_scipy_implementation(name, options):
    """Two seconds of the full loop (the stiff start included) against solve_ivp(DOP853)."""
    t_eval = np.linspace(0.0, 2.0, 21)
    theirs = ref.arm_closed_loop(t_eval, **options)
    traj = _arm.simulate(_arm.loop(name), 2.0, **TIGHT, output_dt=0.1)
    ours = traj.states
    np.testing.assert_allclose(ours.plant.q, theirs["q"], rtol=1e-6, atol=1e-7)
    # sgn(s) chatters near s = 0; both integrators resolve it to about 1e-6.
    np.testing.assert_allclose(ours.plant.dq, theirs["dq"], rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(ours.controller.rho, theirs["rho"], rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(ours.learner.critic_weights, theirs["Wc"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ours.learner.actor_weights, theirs["Wa"], rtol=1e-5, atol=1e-5)
    signals = jax.vmap(_arm.loop(name).signals)(traj.ts, ours)
    # tau carries (ks + 1) s: the 1e-6 state agreement is amplified about 200 times.
    np.testing.assert_allclose(signals.plant_input, theirs["tau"], rtol=1e-5, atol=1e-3)


@pytest.fixture(scope="module", params=["arm_rise", "arm_tv_rise"])
def default_and_tight(request):
    """The shipped config at its tolerances and at tolerances ten times tighter (35 s)."""
    name = request.param
    base = _arm.settings(name)
    sim = _arm.config(name).sim
    tighter = _arm.solver(solver=sim.solver, rtol=sim.rtol / 10, atol=sim.atol / 10)
    t1 = _arm.config(name).sim.t1
    loop = _arm.loop(name)
    return (
        _arm.simulate(loop, t1, **base, output_dt=t1),
        _arm.simulate(loop, t1, **tighter, output_dt=t1),
    )


def test_default_tolerances_are_converged(default_and_tight):
    coarse, fine = default_and_tight
    assert coarse.ok and fine.ok
    for field in ("critic_weights", "actor_weights"):
        a = getattr(coarse.final_state.learner, field)
        b = getattr(fine.final_state.learner, field)
        assert float(jnp.max(jnp.abs(a - b))) < 1e-3
    for metric, samples in ((metrics.rmse, "tracking_error"), (metrics.energy, "plant_input")):
        a, b = metric(getattr(coarse, samples)), metric(getattr(fine, samples))
        assert abs(float(a - b)) < 1e-3 * abs(float(b))


@pytest.mark.slow
def test_fixed_step_rk4_converges_only_below_the_stability_limit():
    """docs/equations.md, numerics: RK4 at 1 ms gets the learned weights wrong; at 0.125 ms
    it agrees."""
    loop = _arm.loop("arm_rise")
    reference = _arm.simulate(loop, 35.0, **_arm.settings("arm_rise"), output_dt=35.0)
    w_ref = reference.final_state.learner.critic_weights
    errors = {}
    for dt in (1e-3, 1.25e-4):
        settings = _arm.solver(solver="rk4", adaptive=False, dt=dt)
        traj = _arm.simulate(loop, 35.0, **settings, output_dt=35.0)
        errors[dt] = float(jnp.max(jnp.abs(traj.final_state.learner.critic_weights - w_ref)))
    assert errors[1.25e-4] < 1e-3
    assert errors[1e-3] > 10 * errors[1.25e-4]


@pytest.mark.slow
@pytest.mark.ci
def test_whole_35_s_arm_run_agrees_with_the_independent_implementation():
    """The thesis's arm run (RISE) over its whole length, the 10 s after the probing
    switch-off at 25 s included, against solve_ivp(DOP853) at rtol = atol = 1e-8: states every
    second, weights, and RMSE (3.44) and E_T (3.45) from each implementation's own 1 ms
    samples. The bounds are about four times the reference's own error, measured by tightening
    it to 1e-9 (5.5e-5 in the weights, 6e-7 in q, 3.4e-6 in q'); E_T differs by 1.5e-6
    relative between the two implementations and by 9e-7 when ours is tightened to 1e-10. A
    probing signal left on after 25 s moves the weights by 0.26 and q' by 0.47. (About a
    minute of SciPy.)"""
    t_eval = np.arange(0.0, 35.0 + 1e-3 / 2, 1e-3)
    theirs = ref.arm_closed_loop(t_eval, rtol=1e-8, atol=1e-8)
    settings = _arm.solver(solver="tsit5", rtol=1e-9, atol=1e-9)
    traj = _arm.simulate(_arm.loop("arm_rise"), 35.0, **settings, output_dt=1.0)
    assert bool(traj.ok)
    every_second = slice(None, None, 1000)
    ours = traj.states
    np.testing.assert_allclose(ours.plant.q, theirs["q"][every_second], rtol=0, atol=4e-6)
    np.testing.assert_allclose(ours.plant.dq, theirs["dq"][every_second], rtol=0, atol=2e-5)
    for field, key in (("critic_weights", "Wc"), ("actor_weights", "Wa")):
        np.testing.assert_allclose(
            getattr(ours.learner, field), theirs[key][every_second], rtol=0, atol=2e-4
        )
    np.testing.assert_array_equal(theirs["n"][t_eval >= 25.0], 0.0)
    rmse = np.sqrt(np.mean(np.sum(theirs["e1"] ** 2, axis=1)))
    energy = np.sum(np.abs(theirs["tau"]))
    assert float(metrics.rmse(traj.tracking_error)) == pytest.approx(rmse, rel=1e-5)
    assert float(metrics.energy(traj.plant_input)) == pytest.approx(energy, rel=1e-5)


def test_vmap_over_gains_equals_single_runs():
    loops = [_arm.loop("arm_rise", f"controller.ks=[{k}, {k}]") for k in (150.0, 210.0, 260.0)]
    batched = jax.tree.map(lambda *xs: jnp.stack(xs), *loops)
    run = eqx.filter_jit(
        eqx.filter_vmap(lambda l: radp.simulate(l, 1.0, **_arm.settings("arm_rise")))
    )
    out = run(batched)
    for i, loop in enumerate(loops):
        single = _arm.simulate(loop, 1.0, **_arm.settings("arm_rise"))
        np.testing.assert_allclose(
            out.final_state.learner.critic_weights[i],
            single.final_state.learner.critic_weights,
            rtol=1e-6,
            atol=1e-8,
        )


def test_a_diverging_variant_is_reported_not_raised():
    loop = _arm.loop("arm_rise")
    bad = eqx.tree_at(lambda l: l.learner.kc, loop, jnp.asarray(jnp.nan))
    batched = jax.tree.map(lambda a, b: jnp.stack([a, b]), loop, bad)
    settings = _arm.solver(rtol=1e-7, atol=1e-7, max_steps=20_000)
    out = eqx.filter_jit(eqx.filter_vmap(lambda l: radp.simulate(l, 0.5, **settings)))(batched)
    assert bool(out.ok[0])
    assert not bool(out.ok[1])
    single = _arm.simulate(loop, 0.5, **settings)
    np.testing.assert_allclose(
        out.final_state.learner.critic_weights[0],
        single.final_state.learner.critic_weights,
        rtol=1e-6,
    )


@pytest.mark.parametrize("adjoint", [dfx.RecursiveCheckpointAdjoint(), dfx.ForwardMode()])
def test_a_loop_that_overflows_stops_at_the_smallest_step_not_the_step_limit(adjoint):
    """kc = 1e300 overflows the critic's update on the first trial step: every trial is
    rejected and shrunk, and once one is not finite even at 1e-12 of the run the solve ends as
    `dt_min_reached` (reported non_finite), after a few dozen steps instead of all 20000. In
    both integration loops: the forward-mode one guesses a first step of NaN from the
    overflowing vector field, which is as dead as the smallest step."""
    loop = _arm.loop("arm_rise", "learner.kc=1e300")
    settings = _arm.solver(rtol=1e-7, atol=1e-7, max_steps=20_000)
    out = _arm.simulate(loop, 0.5, sample_dt=0.01, output_dt=0.1, adjoint=adjoint, **settings)
    assert out.result == dfx.RESULTS.dt_min_reached
    assert int(out.num_steps) < 100


def test_second_call_with_new_values_does_not_recompile():
    settings = _arm.solver(rtol=1e-6, atol=1e-6)
    run = eqx.filter_jit(lambda l: radp.simulate(l, 0.2, **settings))
    run(_arm.loop("arm_rise"))
    size = run._cached._cache_size()
    run(_arm.loop("arm_rise", "controller.beta=7.0", "initial.q=[0.1, 0.2]"))
    assert run._cached._cache_size() == size


def _reset_loop(phi1: float):
    loop = _arm.loop("arm_rise")
    policy = learning.CovarianceReset(phi0=jnp.asarray(300.0), phi1=jnp.asarray(phi1))
    return eqx.tree_at(lambda l: l.learner.covariance_policy, loop, policy)


def test_covariance_reset_fires_where_the_smallest_eigenvalue_crosses_phi1():
    """The first reset time equals the crossing time of the loop without resets."""
    phi1 = 0.5
    settings = _arm.solver(rtol=1e-9, atol=1e-9)
    with_reset = _arm.simulate(_reset_loop(phi1), 0.2, **settings, output_dt=0.001)
    assert int(with_reset.num_events) >= 2
    t_first = float(with_reset.event_times[0])
    plain = _arm.simulate(_arm.loop("arm_rise"), 0.002, **settings, output_dt=1e-6)
    assert t_first < 0.002
    smallest = jnp.linalg.eigvalsh(plain.states.learner.covariance)[:, 0]
    k = int(jnp.argmax(smallest < phi1))
    # Linear interpolation of the eigenvalue sampled every 1 us locates the crossing.
    t_cross = float(
        plain.ts[k - 1]
        + (phi1 - smallest[k - 1])
        / (smallest[k] - smallest[k - 1])
        * (plain.ts[k] - plain.ts[k - 1])
    )
    assert t_first == pytest.approx(t_cross, abs=1e-8)
    # After each reset the covariance restarts at phi0 I, and it never dips below phi1.
    lam = with_reset.states.learner.covariance
    assert float(jnp.min(jnp.linalg.eigvalsh(lam)[:, 0])) > phi1 - 1e-6
    events = with_reset.event_times[: int(with_reset.num_events)]
    assert bool(jnp.all(jnp.diff(events) > 0))
    # Every segment's metric samples are kept: the error sampled every 1 ms is q_ref - q of
    # the states stored at the same times (the reference's offset is 0).
    np.testing.assert_allclose(with_reset.sample_ts, with_reset.ts, rtol=0, atol=1e-15)
    np.testing.assert_allclose(
        with_reset.tracking_error,
        with_reset.states.reference - with_reset.states.plant.q,
        rtol=0,
        atol=1e-12,
    )


def test_running_out_of_events_before_t1_is_reported():
    """A run that needs more resets than `max_events` stops short of t1 and says so."""
    settings = _arm.solver(rtol=1e-8, atol=1e-8, max_events=1)
    traj = _arm.simulate(_reset_loop(0.5), 0.05, **settings, output_dt=0.05)
    assert int(traj.num_events) == 1
    assert not bool(traj.ok)
    assert traj.result == dfx.RESULTS.max_steps_reached


@pytest.mark.slow
@pytest.mark.ci
def test_covariance_reset_under_vmap_matches_single_runs():
    settings = _arm.solver(rtol=1e-8, atol=1e-8)
    loops = [_reset_loop(p) for p in (0.5, 2.0)]
    batched = jax.tree.map(lambda *xs: jnp.stack(xs), *loops)
    out = eqx.filter_jit(eqx.filter_vmap(lambda l: radp.simulate(l, 0.1, **settings)))(batched)
    for i, loop in enumerate(loops):
        single = _arm.simulate(loop, 0.1, **settings)
        assert int(out.num_events[i]) == int(single.num_events)
        np.testing.assert_allclose(out.event_times[i], single.event_times, rtol=1e-9)
        np.testing.assert_allclose(
            out.final_state.learner.critic_weights[i],
            single.final_state.learner.critic_weights,
            rtol=1e-7,
        )


def test_metric_grid_is_exact_and_includes_both_ends():
    traj = _arm.simulate(_arm.loop("arm_rise"), 0.5, **_arm.settings("arm_rise"))
    np.testing.assert_allclose(traj.sample_ts, np.arange(501) * 1e-3, atol=1e-15)
    assert traj.result == dfx.RESULTS.successful


@pytest.mark.slow
@pytest.mark.ci
def test_unrolled_tsit5_takes_the_same_steps_as_diffrax_tsit5():
    """`tsit5_unrolled` is diffrax's Tsit5 with its stages written out (for speed under
    vmap); same tableau, error estimate and interpolation. One step agrees to rounding; over a
    run, rounding in the error estimate (a difference of nearly equal sums) nudges the step
    sizes, so the states agree far below the tolerances but not bit for bit."""
    loop = _arm.loop("arm_rise")
    term = dfx.ODETerm(loop.vector_field)
    y0 = loop.init()
    steps = []
    for solver in (SOLVERS["tsit5_unrolled"](), dfx.Tsit5()):
        state = solver.init(term, 0.0, 1e-3, y0, loop)
        y1, _, dense, _, _ = solver.step(term, 0.0, 1e-3, y0, loop, state, False)
        steps.append((y1, dense["k"]))
    for a, b in zip(jax.tree.leaves(steps[0]), jax.tree.leaves(steps[1]), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)
    runs = [
        _arm.simulate(loop, 0.5, **_arm.solver(solver=name, rtol=tol, atol=tol))
        for name, tol in (("tsit5_unrolled", 1e-8), ("tsit5", 1e-8), ("tsit5", 1e-12))
    ]
    assert int(runs[0].num_steps) == int(runs[1].num_steps)
    unrolled, tsit5, reference = (jax.tree.leaves(run.final_state) for run in runs)
    # The two differ by less than either's own error at this tolerance.
    for a, b, exact in zip(unrolled, tsit5, reference, strict=True):
        assert np.linalg.norm(a - b) <= np.linalg.norm(b - exact) + 1e-13


@pytest.mark.parametrize(
    "adjoint",
    [
        dfx.RecursiveCheckpointAdjoint(),
        pytest.param(dfx.ForwardMode(), marks=[pytest.mark.slow, pytest.mark.ci]),
    ],
)
def test_implicit_solver_solves_the_loop(adjoint):
    """An implicit solver differentiates the vector field forwards (its Newton Jacobian): with
    either adjoint, Kvaerno3 on a user pendulum with an observer ends where tight Tsit5 does."""
    from .test_user_observer import pendulum_with_observer

    loop = pendulum_with_observer()
    kvaerno = _arm.solver(solver="kvaerno3", rtol=1e-8, atol=1e-8)
    implicit = _arm.simulate(loop, 0.2, **kvaerno, adjoint=adjoint)
    exact = _arm.simulate(loop, 0.2, **TIGHT)
    assert bool(implicit.ok)
    for a, b in zip(
        jax.tree.leaves(implicit.final_state), jax.tree.leaves(exact.final_state), strict=True
    ):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)


# --- A fixed-step run from t0 != 0 whose every sample is a closed form ------------------------


def test_a_fixed_step_euler_run_from_t0_is_the_euler_recursion():
    """The observer's estimation error of `_nondegenerate.observed_regulator` obeys
    `e' = -H e` (linear in the loop's state), so forward Euler with steps of `dt` from `t0`
    gives `e_k = d (1 - H dt)^k` exactly at `t0 + k dt`, and `x` its own Euler recursion
    from `x0`: `solver`, the fixed steps, `dt0`,
    `t0`, `t1`, `sample_dt`, `output_dt` and `max_steps` (exactly the steps needed) each
    show in the samples (a Runge-Kutta method, another step or another start would not give
    these numbers)."""
    loop = _nondegenerate.observed_regulator(drift=lambda x: -x)
    traj = eqx.filter_jit(radp.simulate)(
        loop,
        1.5,
        t0=0.5,
        solver=dfx.Euler(),
        stepsize_controller=dfx.ConstantStepSize(),
        dt0=0.05,
        max_steps=20,
        sample_dt=0.05,
        output_dt=0.25,
    )
    assert bool(traj.ok) and int(traj.num_steps) == 20
    np.testing.assert_allclose(traj.sample_ts, 0.5 + 0.05 * np.arange(21), atol=1e-14)
    np.testing.assert_allclose(traj.ts, 0.5 + 0.25 * np.arange(5), atol=1e-14)
    rate = _nondegenerate.regulator_rate()
    expected = _nondegenerate.REGULATOR_D * (1 - rate * 0.05) ** np.arange(21)
    np.testing.assert_allclose(traj.estimation_error[:, 0], expected, rtol=1e-12, atol=1e-15)
    # x' = f(x) + g (u + d) = -x + g e (the compensation u = -Delta_hat), from x0 = 0.5.
    x = [0.5]
    for e in expected[:-1]:
        x.append(x[-1] + 0.05 * (-x[-1] + _nondegenerate.REGULATOR_G * e))
    np.testing.assert_allclose(traj.states.plant[:, 0], x[::5], rtol=1e-12)


def test_a_grid_whose_step_divides_the_window_in_floating_point_error_is_whole():
    """0.3 / 0.1 is 2.9999999999999996 in floating point: the grid still has its 4 points."""
    from robust_adp.engine import time_grid

    np.testing.assert_allclose(time_grid(0.0, 0.3, 0.1), [0.0, 0.1, 0.2, 0.3], rtol=0, atol=1e-15)
    assert time_grid(0.0, 0.3, 0.1)[-1] == 0.3
    assert len(time_grid(1.0, 1.7, 0.1)) == 8
    with pytest.raises(ValueError, match="not a whole number of steps"):
        time_grid(0.0, 0.35, 0.1)


def test_a_solve_stopped_at_the_smallest_step_is_non_finite_even_with_a_finite_state():
    """A solve that `DivergenceStop` ended (no finite trial step even at the smallest step
    size, `dt_min_reached`) counts as diverged, whatever its last accepted state was."""
    from types import SimpleNamespace

    from robust_adp.engine import STATUS, status_code

    def code(result, finite):
        return STATUS[int(status_code(SimpleNamespace(result=result, final_finite=finite)))]

    assert code(dfx.RESULTS.dt_min_reached, jnp.asarray(True)) == "non_finite"
    assert code(dfx.RESULTS.successful, jnp.asarray(True)) == "ok"
    assert code(dfx.RESULTS.successful, jnp.asarray(False)) == "non_finite"
    assert code(dfx.RESULTS.max_steps_reached, jnp.asarray(True)) == "step_limit"
    assert code(dfx.RESULTS.max_steps_reached, jnp.asarray(False)) == "non_finite"


@pytest.mark.parametrize("solver", ["tsit5_unrolled", "rk4"])
def test_the_packages_solvers_evaluate_each_stage_at_its_own_time(solver):
    """`y' = t^3` has `y(1) = 1/4`; fourth- and fifth-order methods integrate a cubic exactly,
    which they do only if each stage is evaluated at `t0 + c dt`."""
    term = dfx.ODETerm(lambda t, y, args: t**3 * jnp.ones_like(y))
    solution = dfx.diffeqsolve(
        term, SOLVERS[solver](), 0.0, 1.0, 0.25, jnp.zeros(1),
        stepsize_controller=dfx.ConstantStepSize(),
    )  # fmt: skip
    assert float(solution.ys[-1, 0]) == pytest.approx(0.25, rel=1e-13)


@pytest.mark.parametrize("adjoint", [dfx.ForwardMode(), dfx.RecursiveCheckpointAdjoint()])
def test_the_unrolled_tsit5_evaluates_the_field_afresh_after_a_jump(adjoint):
    """`x' = -2 x`, tripling its rate at the declared jump t = 0.3: x(1) = exp(-0.6 - 4.2).
    The step after the jump starts from the new field, not the old one's last stage (which
    the step-size control would only make up for by rejecting steps until they are tiny)."""
    from robust_adp.engine import UnrolledTsit5

    from .test_integrate import Decay, DecayWithSwitch

    options = dict(
        solver=UnrolledTsit5(), stepsize_controller=dfx.PIDController(rtol=1e-10, atol=1e-12),
        adjoint=adjoint, output_dt=0.5,
    )  # fmt: skip
    traj = radp.simulate(DecayWithSwitch(rate=2.0, reset=False), 1.0, **options)
    smooth = radp.simulate(Decay(rate=2.0, reset=False), 1.0, **options)
    assert bool(traj.ok)
    assert float(traj.final_state[0]) == pytest.approx(np.exp(-0.6 - 4.2), rel=1e-8)
    assert int(traj.num_rejected_steps) <= int(smooth.num_rejected_steps) + 2


def test_one_rk4_step_of_exponential_growth_is_its_fourth_order_taylor_polynomial():
    """`y' = y`, one classical RK4 step of h: `1 + h + h^2/2 + h^3/6 + h^4/24` exactly, which
    each stage built from the previous one gives (and no other combination of them)."""
    h = 0.5
    solution = dfx.diffeqsolve(
        dfx.ODETerm(lambda t, y, args: y), SOLVERS["rk4"](), 0.0, h, h, jnp.ones(1),
        stepsize_controller=dfx.ConstantStepSize(),
    )  # fmt: skip
    taylor = 1 + h + h**2 / 2 + h**3 / 6 + h**4 / 24
    assert float(solution.ys[-1, 0]) == pytest.approx(taylor, rel=1e-15)


def test_the_unrolled_tsit5_takes_the_same_step_as_diffraxs_tsit5():
    """On a nonlinear, non-autonomous field, one fixed step of each: equal to rounding."""
    term = dfx.ODETerm(lambda t, y, args: jnp.sin(3.0 * t) * y - y**3 + jnp.array([0.2, -0.1]))
    y0 = jnp.array([0.7, -1.3])
    steps = [
        dfx.diffeqsolve(
            term, solver, 0.1, 0.5, 0.4, y0, stepsize_controller=dfx.ConstantStepSize()
        ).ys[-1]
        for solver in (SOLVERS["tsit5_unrolled"](), dfx.Tsit5())
    ]
    np.testing.assert_allclose(steps[0], steps[1], rtol=1e-14, atol=1e-15)
