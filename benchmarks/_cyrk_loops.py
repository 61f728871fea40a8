"""CyRK baseline of the thesis's two closed loops: `_numba_loops.py`'s numba right-hand sides
integrated by CyRK's compiled adaptive solvers (`CyRK.nbsolve2_ivp`, its C++ `cysolve_ivp`
backend called from numba), one trajectory per thread and `numba.prange` over the variants.

Each right-hand side is wrapped as a C callback `void(double* dy, double t, double* y,
double* args)` (`CyRK.cyjit`). The callback's `args` array carries the packed parameters, the
constant matrices, the arm's probing flag, an evaluation counter and the right-hand side's
work arrays: CyRK copies `args` into each solve, so the counter and the work arrays are
private to one solve. The counter is read back through CyRK's accessor of that copy
(`CyRK.nb.numba_solver.c_get_args_ptr`).

Metrics have the definitions of `_numba_loops.py`: sums over the 1 ms sample grid, the state
at the sample times from CyRK's `t_eval` (its dense output), the plant input from one more
right-hand side at each of them (evaluated here: CyRK's own "extra outputs" would evaluate
the right-hand side twice per sample).

`nbsolve2_ivp` has no events, so discontinuities are handled by integrating piecewise:

- Arm: a solve up to the probing switch-off `t_probe_off` with the probing on, then one from
  there with it off. The sample at `t_probe_off` sees the probing off.
- Vessel: covariance resetting (4.29) in windows of `window` seconds. After each window the
  reset condition (lam's smallest eigenvalue above phi1, `_numba_loops._min_eig_above`) is
  tested at its samples; on a downward crossing between two samples the interval between them
  is integrated again with dense output from the earlier sample, the crossing time is located
  by bisection on it, lam is set to phi0 I and the integration restarts there (the rest of the
  window is discarded). So a crossing is found to the sample spacing first (a crossing and
  recrossing within 1 ms is missed), then to rounding.

Every solve chooses its first step afresh (CyRK's default, as a restarted SciPy `solve_ivp`
does).

Steps: CyRK reports the accepted steps (`steps_taken`). Rejected steps are derived from the
counted evaluations where a method's evaluations per attempt are fixed (RK23 3, RK45 and
Tsit5 6, after 2 for the initial derivative and the first-step guess); for the other methods
(DOP853 and the Verner pairs evaluate extra stages for their dense output) they are reported
as -1.
"""

import math
import time

import CyRK
import numba
import numpy as np
from _numba_adaptive import _first_sample_off
from _numba_loops import (
    _A_PROBING,
    _A_TOFF,
    _ARM_NPARAM,
    _ARM_OFFSETS,
    _ARM_SPEC,
    _ARM_WORK,
    _JIT,
    _V_PHI0,
    _V_PHI1,
    _V_R,
    _V_RESET,
    _VESSEL_NPARAM,
    _VESSEL_OFFSETS,
    _VESSEL_SPEC,
    _VESSEL_WORK,
    ARM_NSTATE,
    SAMPLE_DT,
    VESSEL_NSTATE,
    _arm_init,
    _arm_rhs,
    _arm_setup,
    _inverse3,
    _min_eig_above,
    _pack,
    _vessel_init,
    _vessel_rhs,
    arm_params,
    vessel_params,
)
from CyRK import cyjit, nbsolve2_ivp
from CyRK.nb.numba_solver import c_get_args_ptr, c_get_args_size
from numba import carray

CYRK_VERSION = CyRK.__version__
METHODS = ("RK23", "RK45", "DOP853", "Tsit5", "Vern7", "Vern8")
# Right-hand sides per step attempt of the methods whose rejected steps can be derived.
EVALS_PER_ATTEMPT = {"RK23": 3, "RK45": 6, "Tsit5": 6}

# Per-variant counters returned by the kernels.
_C_ACCEPTED, _C_REJECTED, _C_RHS, _C_RHS_SAMPLES, _C_RESETS, _C_SOLVES = range(6)
_NCOUNT = 6

# args layout of the arm callback: parameters, R^-1 (4), eps0 (2), probing flag, counter, work.
_AA_RI = _ARM_NPARAM
_AA_EPS0 = _AA_RI + 4
_AA_PROBE = _AA_EPS0 + 2
_AA_COUNT = _AA_PROBE + 1
_AA_WORK = _AA_COUNT + 1
_ARM_NARGS = _AA_WORK + _ARM_WORK

# args layout of the vessel callback: parameters, R^-1 (9), counter, work.
_VA_RI = _VESSEL_NPARAM
_VA_COUNT = _VA_RI + 9
_VA_WORK = _VA_COUNT + 1
_VESSEL_NARGS = _VA_WORK + _VESSEL_WORK


def _arm_diffeq(dy_ptr, t, y_ptr, args_ptr):
    """CyRK callback of the arm: dy = `_arm_rhs(t, y)`; counts the evaluation in args."""
    y = carray(y_ptr, (ARM_NSTATE,))
    dy = carray(dy_ptr, (ARM_NSTATE,))
    a = carray(args_ptr, (_ARM_NARGS,))
    _arm_rhs(
        t,
        y,
        a[:_ARM_NPARAM],
        a[_AA_RI : _AA_RI + 4],
        a[_AA_EPS0 : _AA_EPS0 + 2],
        a[_AA_PROBE] != 0.0,
        dy,
        a[_AA_WORK:],
    )
    a[_AA_COUNT] += 1.0


def _vessel_diffeq(dy_ptr, t, y_ptr, args_ptr):
    """CyRK callback of the vessel: dy = `_vessel_rhs(t, y)`; counts the evaluation in args."""
    y = carray(y_ptr, (VESSEL_NSTATE,))
    dy = carray(dy_ptr, (VESSEL_NSTATE,))
    a = carray(args_ptr, (_VESSEL_NARGS,))
    _vessel_rhs(t, y, a[:_VESSEL_NPARAM], a[_VA_RI : _VA_RI + 9], dy, a[_VA_WORK:])
    a[_VA_COUNT] += 1.0


_ADDRESSES = {}


def _address(name):
    """The compiled callback's address (compiled on first use)."""
    if name not in _ADDRESSES:
        fn = _arm_diffeq if name == "arm" else _vessel_diffeq
        _ADDRESSES[name] = cyjit(fn).address
    return _ADDRESSES[name]


@numba.njit(**_JIT)
def _solved_count(sol, index):
    """The evaluation counter at `args[index]` of a finished solve (CyRK's copy of args)."""
    nbytes = c_get_args_size(sol._ptr)
    args = carray(c_get_args_ptr(sol._ptr), (nbytes,)).view(np.float64)
    return int(args[index])


@numba.njit(**_JIT)
def _book(sol, index, per_attempt, counts):
    """Add one solve's accepted steps, evaluations and (derived) rejected steps to `counts`."""
    evals = _solved_count(sol, index)
    steps = int(sol.steps_taken)
    counts[_C_ACCEPTED] += steps
    counts[_C_RHS] += evals
    counts[_C_SOLVES] += 1
    if per_attempt > 0 and counts[_C_REJECTED] >= 0:
        counts[_C_REJECTED] += (evals - 2) // per_attempt - steps
    else:
        counts[_C_REJECTED] = -1


# ---------------------------------------------------------------------------------------------
# Arm
# ---------------------------------------------------------------------------------------------


@numba.njit(**_JIT)
def _arm_solve(address, t0, t1, y0, t_eval, args, rtol, atol, method, per_attempt, counts):
    """One CyRK solve of the arm over [t0, t1], output at `t_eval`; None if it failed."""
    args[_AA_COUNT] = 0.0
    sol = nbsolve2_ivp(
        address,
        (t0, t1),
        y0,
        method=method,
        t_eval=t_eval,
        args=args,
        rtol=rtol,
        atol=atol,
        expected_size=t_eval.size,
    )
    if sol.success and sol.size == t_eval.size:
        _book(sol, _AA_COUNT, per_attempt, counts)
        return sol, True
    return sol, False


@numba.njit(**_JIT)
def _arm_sample(t, row, p, ri, eps0, on, ds, work):
    """(|e1|^2, sum_i |tau_i|) at one sample."""
    e1 = row[4] - row[0]
    e2 = row[5] - row[1]
    tau1, tau2 = _arm_rhs(t, row, p, ri, eps0, on, ds, work)
    return e1 * e1 + e2 * e2, abs(tau1) + abs(tau2)


@numba.njit(**_JIT)
def _arm_trajectory(address, p, samples, rtol, atol, method, per_attempt, y, counts):
    """One CyRK run of the arm from t = 0 (`y` receives the final state); returns
    (RMSE of e1, E_T, success).

    Without a switch-off inside (0, t1) it is one solve with the samples as `t_eval`. With
    one, the first solve ends at t_off (its samples, then t_off itself for the restart state)
    with the probing on; the second starts there with it off (t_off, then the later samples;
    its first point is a sample when t_off is a sample time).
    """
    n = ARM_NSTATE
    args = np.zeros(_ARM_NARGS)
    args[:_ARM_NPARAM] = p
    y0 = np.empty(n)
    _arm_init(p, y0)
    ri, eps0 = _arm_setup(p, y0)
    args[_AA_RI : _AA_RI + 4] = ri
    args[_AA_EPS0 : _AA_EPS0 + 2] = eps0
    ds = np.empty(n)
    work = np.empty(_ARM_WORK)
    counts[:] = 0

    t_end = samples * SAMPLE_DT
    probing = p[_A_PROBING] != 0.0
    t_off = p[_A_TOFF]
    j_off = _first_sample_off(p)
    split = probing and 0.0 < t_off < t_end
    x_off = t_off / SAMPLE_DT
    on_grid = split and abs(x_off - j_off) <= 1e-9 * max(1.0, x_off)

    # First solve: samples 0..j_last, then t_off when split.
    j_last = j_off - 1 if split else samples
    t_eval = np.empty(j_last + 1 + int(split))
    for j in range(j_last + 1):
        t_eval[j] = j * SAMPLE_DT
    if split:
        t_eval[j_last + 1] = t_off
    args[_AA_PROBE] = 1.0 if (probing and t_off > 0.0) else 0.0
    sol, ok = _arm_solve(
        address,
        0.0,
        t_off if split else t_end,
        y0,
        t_eval,
        args,
        rtol,
        atol,
        method,
        per_attempt,
        counts,
    )
    squared = 0.0
    energy = 0.0
    if ok:
        ys = sol.y.T  # (points, state), C-contiguous
        for j in range(j_last + 1):
            e2, e_t = _arm_sample(j * SAMPLE_DT, ys[j], p, ri, eps0, j < j_off, ds, work)
            squared += e2
            energy += e_t
        counts[_C_RHS_SAMPLES] += j_last + 1
        y0[:] = ys[ys.shape[0] - 1]
    sol.free()

    if ok and split:
        # Second solve: t_off (sample j_off when on the grid), then the later samples.
        j_first = j_off + 1 if on_grid else j_off
        t_eval = np.empty(samples - j_first + 2)
        t_eval[0] = t_off
        for j in range(j_first, samples + 1):
            t_eval[1 + j - j_first] = j * SAMPLE_DT
        args[_AA_PROBE] = 0.0
        sol, ok = _arm_solve(
            address, t_off, t_end, y0, t_eval, args, rtol, atol, method, per_attempt, counts
        )
        if ok:
            ys = sol.y.T
            if on_grid:
                e2, e_t = _arm_sample(t_off, ys[0], p, ri, eps0, False, ds, work)
                squared += e2
                energy += e_t
                counts[_C_RHS_SAMPLES] += 1
            for j in range(j_first, samples + 1):
                row = ys[1 + j - j_first]
                e2, e_t = _arm_sample(j * SAMPLE_DT, row, p, ri, eps0, False, ds, work)
                squared += e2
                energy += e_t
            counts[_C_RHS_SAMPLES] += samples - j_first + 1
            y0[:] = ys[ys.shape[0] - 1]
        sol.free()

    counts[_C_RHS] += counts[_C_RHS_SAMPLES]
    y[:] = y0
    if not ok or not np.isfinite(squared + energy) or not np.all(np.isfinite(y)):
        return np.nan, np.nan, False
    return math.sqrt(squared / (samples + 1)), energy, True


@numba.njit(parallel=True, **_JIT)
def _arm_kernel(
    address, params, samples, rtol, atol, method, per_attempt, final, rmse, energy, ok, counts
):
    for v in numba.prange(params.shape[0]):
        r, e, good = _arm_trajectory(
            address, params[v], samples, rtol, atol, method, per_attempt, final[v], counts[v]
        )
        rmse[v] = r
        energy[v] = e
        ok[v] = good


# ---------------------------------------------------------------------------------------------
# Vessel
# ---------------------------------------------------------------------------------------------


@numba.njit(**_JIT)
def _vessel_sample(t, row, p, ri, ds, work):
    """(|e_eta|^2, sum_i |tau_i|) at one sample."""
    e0 = row[0] - row[6]
    e1 = row[1] - row[7]
    e2 = row[2] - row[8]
    tau0, tau1, tau2 = _vessel_rhs(t, row, p, ri, ds, work)
    return e0 * e0 + e1 * e1 + e2 * e2, abs(tau0) + abs(tau1) + abs(tau2)


@numba.njit(**_JIT)
def _locate_reset(address, args, ta, ya, tb, rtol, atol, method, per_attempt, phi1, work, counts):
    """Integrate (ta, tb] again from `ya` with dense output and bisect for the first time lam's
    smallest eigenvalue is not above phi1 (tb if it stays above). Returns (time, state, ok)."""
    args[_VA_COUNT] = 0.0
    sol = nbsolve2_ivp(
        address, (ta, tb), ya, method=method, dense_output=True, args=args, rtol=rtol, atol=atol
    )
    if not sol.success:
        sol.free()
        return tb, ya.copy(), False
    _book(sol, _VA_COUNT, per_attempt, counts)
    lo = ta
    hi = tb
    tol = 4.0 * 2.220446049250313e-16 * max(1.0, abs(tb))
    while hi - lo > tol:
        mid = 0.5 * (lo + hi)
        if _min_eig_above(sol.call(mid)[:, 0], 33, phi1, work):
            lo = mid
        else:
            hi = mid
    state = sol.call(hi)[:, 0].copy()
    sol.free()
    return hi, state, True


@numba.njit(**_JIT)
def _vessel_trajectory(address, p, samples, rtol, atol, method, per_attempt, window, y, counts):
    """One CyRK run of the vessel from t = 0 (`y` receives the final state) in windows of
    `window` samples; returns (RMSE of e_eta, E_T, success)."""
    n = VESSEL_NSTATE
    args = np.zeros(_VESSEL_NARGS)
    args[:_VESSEL_NPARAM] = p
    ri = np.empty(9)
    _inverse3(p, _V_R, ri)
    args[_VA_RI : _VA_RI + 9] = ri
    ds = np.empty(n)
    work = np.empty(_VESSEL_WORK)
    factor = work[36:]
    counts[:] = 0
    reset = p[_V_RESET] != 0.0
    phi1 = p[_V_PHI1]

    y0 = np.empty(n)
    _vessel_init(p, y0)
    # Sample 0 is the initial state.
    squared, energy = _vessel_sample(0.0, y0, p, ri, ds, work)
    counts[_C_RHS_SAMPLES] += 1
    t0 = 0.0
    j_next = 1
    ok = True
    step = window if reset else samples
    while ok and j_next <= samples:
        j_last = min(j_next + step - 1, samples)
        m = j_last - j_next + 1
        t_eval = np.empty(m + 1)
        t_eval[0] = t0
        for i in range(m):
            t_eval[1 + i] = (j_next + i) * SAMPLE_DT
        args[_VA_COUNT] = 0.0
        sol = nbsolve2_ivp(
            address,
            (t0, t_eval[m]),
            y0,
            method=method,
            t_eval=t_eval,
            args=args,
            rtol=rtol,
            atol=atol,
            expected_size=t_eval.size,
        )
        if not (sol.success and sol.size == t_eval.size):
            sol.free()
            ok = False
            break
        _book(sol, _VA_COUNT, per_attempt, counts)
        ys = sol.y.T  # (points, state); row 0 is the window's start
        # The first sample after a downward crossing of the reset threshold, if any.
        cross = -1
        if reset:
            above = _min_eig_above(ys[0], 33, phi1, factor)
            for i in range(1, m + 1):
                now = _min_eig_above(ys[i], 33, phi1, factor)
                if above and not now:
                    cross = i
                    break
                above = now
        last = m if cross < 0 else cross - 1
        for i in range(1, last + 1):
            e2, e_t = _vessel_sample(t_eval[i], ys[i], p, ri, ds, work)
            squared += e2
            energy += e_t
            counts[_C_RHS_SAMPLES] += 1
        if cross < 0:
            y0[:] = ys[m]
            t0 = t_eval[m]
            j_next = j_last + 1
            sol.free()
        else:
            ta = t_eval[cross - 1]
            ya = ys[cross - 1].copy()
            tb = t_eval[cross]
            sol.free()
            t_reset, state, good = _locate_reset(
                address, args, ta, ya, tb, rtol, atol, method, per_attempt, phi1, factor, counts
            )
            if not good:
                ok = False
                break
            j_next += last
            if t_reset >= tb:
                # The crossing is at the sample itself: it is taken before the reset.
                e2, e_t = _vessel_sample(tb, state, p, ri, ds, work)
                squared += e2
                energy += e_t
                counts[_C_RHS_SAMPLES] += 1
                j_next += 1
            for i in range(144):
                state[33 + i] = 0.0
            for i in range(12):
                state[33 + 13 * i] = p[_V_PHI0]
            counts[_C_RESETS] += 1
            y0[:] = state
            t0 = t_reset
        if not np.isfinite(squared + energy):
            ok = False
    counts[_C_RHS] += counts[_C_RHS_SAMPLES]
    y[:] = y0
    if not ok or not np.all(np.isfinite(y)):
        return np.nan, np.nan, False
    return math.sqrt(squared / (samples + 1)), energy, True


@numba.njit(parallel=True, **_JIT)
def _vessel_kernel(
    address,
    params,
    samples,
    rtol,
    atol,
    method,
    per_attempt,
    window,
    final,
    rmse,
    energy,
    ok,
    counts,
):
    for v in numba.prange(params.shape[0]):
        r, e, good = _vessel_trajectory(
            address,
            params[v],
            samples,
            rtol,
            atol,
            method,
            per_attempt,
            window,
            final[v],
            counts[v],
        )
        rmse[v] = r
        energy[v] = e
        ok[v] = good


# ---------------------------------------------------------------------------------------------
# Batches
# ---------------------------------------------------------------------------------------------


def _prepare(t1, rtol, atol, method):
    samples = round(t1 / SAMPLE_DT)
    if not t1 > 0 or abs(samples * SAMPLE_DT - t1) > 1e-9 * max(1.0, t1):
        raise ValueError(f"t1={t1:g} must be a positive whole number of 1 ms samples")
    if not (rtol > 0 and atol > 0):
        raise ValueError(f"rtol and atol must be positive, got rtol={rtol:g}, atol={atol:g}")
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, not {method!r}")
    return samples, EVALS_PER_ATTEMPT.get(method, 0)


def _result(final, rmse, energy, ok, counts):
    return {
        "rmse": rmse,
        "energy": energy,
        "final_state": final,
        "ok": ok,
        "num_accepted": counts[:, _C_ACCEPTED],
        "num_rejected": counts[:, _C_REJECTED],
        "num_rhs": counts[:, _C_RHS],
        "num_rhs_samples": counts[:, _C_RHS_SAMPLES],
        "num_resets": counts[:, _C_RESETS],
        "num_solves": counts[:, _C_SOLVES],
    }


def _outputs(count, nstate):
    return (
        np.empty((count, nstate)),
        np.empty(count),
        np.empty(count),
        np.empty(count, dtype=np.bool_),
        np.zeros((count, _NCOUNT), dtype=np.int64),
    )


def arm_batch_cyrk(
    params_list: list[dict], t1: float, rtol: float, atol: float, method: str
) -> dict[str, np.ndarray]:
    """Run `len(params_list)` arm variants in parallel with CyRK's `method` to `t1`.

    `params_list` holds `_numba_loops.arm_params()` dicts; `t1` must be a whole number of 1 ms
    samples. Returns what `_numba_loops.arm_batch` returns (`rmse`, `energy`, `final_state`
    (V, 90), `ok`) and per variant `num_accepted` (steps), `num_rejected` (-1 where not
    derivable), `num_rhs` (all right-hand sides), `num_rhs_samples` (those of the samples),
    `num_resets` (0) and `num_solves` (CyRK calls).
    """
    samples, per_attempt = _prepare(t1, rtol, atol, method)
    params = _pack(params_list, _ARM_SPEC, _ARM_OFFSETS, _ARM_NPARAM, "arm")
    final, rmse, energy, ok, counts = _outputs(params.shape[0], ARM_NSTATE)
    _arm_kernel(
        _address("arm"),
        params,
        samples,
        float(rtol),
        float(atol),
        method,
        per_attempt,
        final,
        rmse,
        energy,
        ok,
        counts,
    )
    return _result(final, rmse, energy, ok, counts)


def vessel_batch_cyrk(
    params_list: list[dict],
    t1: float,
    rtol: float,
    atol: float,
    method: str,
    window: float = 1.0,
) -> dict[str, np.ndarray]:
    """Run `len(params_list)` vessel variants in parallel with CyRK's `method` to `t1`.

    With covariance resetting on, the run is integrated in windows of `window` seconds (a
    whole number of 1 ms samples), see the module docstring. Returns what
    `_numba_loops.vessel_batch` returns (`rmse`, `energy`, `final_state` (V, 180), `ok`,
    `num_resets`) and the counters of `arm_batch_cyrk`.
    """
    samples, per_attempt = _prepare(t1, rtol, atol, method)
    window_samples = round(window / SAMPLE_DT)
    if window_samples < 1 or abs(window_samples * SAMPLE_DT - window) > 1e-9 * max(1.0, window):
        raise ValueError(f"window={window:g} must be a positive whole number of 1 ms samples")
    params = _pack(params_list, _VESSEL_SPEC, _VESSEL_OFFSETS, _VESSEL_NPARAM, "vessel")
    final, rmse, energy, ok, counts = _outputs(params.shape[0], VESSEL_NSTATE)
    _vessel_kernel(
        _address("vessel"),
        params,
        samples,
        float(rtol),
        float(atol),
        method,
        per_attempt,
        window_samples,
        final,
        rmse,
        energy,
        ok,
        counts,
    )
    return _result(final, rmse, energy, ok, counts)


def warmup() -> float:
    """Compile the callbacks and both kernels and return the seconds."""
    start = time.perf_counter()
    arm_batch_cyrk([arm_params(), arm_params(controller="tv_rise")], SAMPLE_DT, 1e-6, 1e-6, "Tsit5")
    vessel_batch_cyrk([vessel_params(), vessel_params(ndo=False)], SAMPLE_DT, 1e-6, 1e-6, "Tsit5")
    return time.perf_counter() - start


__all__ = [
    "CYRK_VERSION",
    "METHODS",
    "arm_batch_cyrk",
    "vessel_batch_cyrk",
    "warmup",
]
