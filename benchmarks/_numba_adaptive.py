"""Compiled adaptive baseline of the thesis's two closed loops: numba, Dormand-Prince 5(4).

The adaptive counterpart of `_numba_loops.py`'s fixed-step RK4: the same right-hand sides
(`_arm_rhs`, `_vessel_rhs`), parameters, initial states and metric definitions, one
trajectory per thread and `numba.prange` over the variants of a batch.

The integrator is the Dormand-Prince 5(4) pair as SciPy's `RK45` has it: seven stages, the
last one the derivative at the step's end (first same as last, so six evaluations per step
attempt), the fifth-order solution propagated, Hairer's error estimate `h sum_i E_i k_i`
measured in the RMS norm with the scale `atol + rtol max(|y_n|, |y_n+1|)`, and the first step
chosen by Hairer's algorithm (`scipy.integrate._ivp.common.select_initial_step`). The step
controller is Hairer's `DOPRI5` one: an accepted step is followed by
`h_new = h clip(0.9 err^-(1/5 - 0.75 beta) err_prev^beta, 0.2, 10)` (no growth right after a
rejection), a rejected one is retried with `h max(0.9 err^-(1/5 - 0.75 beta), 0.2)`. `beta = 0` (the
default) is the I controller of SciPy's `RK45` (the same factors); `beta = 0.04` is
`DOPRI5`'s stabilised (PI) controller.

Metrics are the ones of the fixed-step loop, sums over the fixed sample grid
`0, 1 ms, ..., t1` (both ends): RMSE (3.44) of the tracking error and E_T (3.45) of the plant
input. Steps are not forced onto the grid: the state at each sample time inside an accepted
step comes from the step's dense output (the fourth-order Dormand-Prince interpolant,
SciPy's `RK45.P`), and the right-hand side is evaluated there for the plant input. Each
sample therefore costs one right-hand side, counted apart from the integrator's.

Discontinuities are stopped at and restarted from, as the SciPy reference does:

- Arm: the probing switch-off at `t_probe_off`. A step that would cross it is shortened to
  end on it; every stage of that step sees the probing on (its left limit), and the
  integration restarts there (a fresh derivative, the step size kept) with the probing off.
  The sample at `t_probe_off` (when it is a sample time) sees the probing off, as in the RK4
  loop and in `scipy_reference`.
- Vessel: covariance resetting (4.29). After every accepted step the smallest eigenvalue of
  sym(lam) is tested against phi1 (the Cholesky test of `_numba_loops._min_eig_above`); on a
  downward crossing the crossing time is located by bisection on the step's dense output
  (to a few rounding units of t), the step is cut there, lam is set to phi0 I and the
  integration restarts from that time (a fresh derivative, the step size kept). The samples
  up to the crossing come from the cut step, the later ones from the restarted integration.

The RISE `sgn(s)` jumps and the `|.|` kinks are not located; the error control shrinks the
steps across them.

Thesis: eqs. (3.1)-(3.43) (arm), (4.1)-(4.31) (vessel).
"""

import math
import time

import numba
import numpy as np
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

# ---------------------------------------------------------------------------------------------
# Dormand-Prince 5(4): the coefficients of SciPy's RK45 (checked by check_adaptive_baselines.py)
# ---------------------------------------------------------------------------------------------

C2, C3, C4, C5 = 1 / 5, 3 / 10, 4 / 5, 8 / 9
A21 = 1 / 5
A31, A32 = 3 / 40, 9 / 40
A41, A42, A43 = 44 / 45, -56 / 15, 32 / 9
A51, A52, A53, A54 = 19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729
A61, A62, A63, A64, A65 = 9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656
# Fifth-order weights (B2 = 0); they are also the last stage's coefficients.
B1, B3, B4, B5, B6 = 35 / 384, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84
# Error weights E = B - B_hat of the embedded fourth-order solution (E2 = 0), for k1..k7.
E1, E3, E4, E5, E6, E7 = -71 / 57600, 71 / 16695, -71 / 1920, 17253 / 339200, -22 / 525, 1 / 40
# Dense output: y(t + x h) = y + h sum_i b_i(x) k_i, b_i(x) = sum_m P[i, m] x^(m+1) (row 2 is 0).
P = np.array(
    [
        [1.0, -8048581381 / 2820520608, 8663915743 / 2820520608, -12715105075 / 11282082432],
        [0.0, 0.0, 0.0, 0.0],
        [0.0, 131558114200 / 32700410799, -68118460800 / 10900136933, 87487479700 / 32700410799],
        [0.0, -1754552775 / 470086768, 14199869525 / 1410260304, -10690763975 / 1880347072],
        [
            0.0,
            127303824393 / 49829197408,
            -318862633887 / 49829197408,
            701980252875 / 199316789632,
        ],
        [0.0, -282668133 / 205662961, 2019193451 / 616988883, -1453857185 / 822651844],
        [0.0, 40617522 / 29380423, -110615467 / 29380423, 69997945 / 29380423],
    ]
)
SAFETY = 0.9
MIN_FACTOR = 0.2
MAX_FACTOR = 10.0
ERROR_EXPONENT = 1.0 / 5.0  # 1 / (order of the error estimate + 1)
MAX_STEPS = 10_000_000  # per trajectory (accepted and rejected), a guard against a stalled run

_ARM = 0
_VESSEL = 1

# Per-variant counters returned by the kernels.
_C_ACCEPTED, _C_REJECTED, _C_RHS, _C_RHS_SAMPLES, _C_RESETS = range(5)
_NCOUNT = 5


# ---------------------------------------------------------------------------------------------
# The two loops behind one interface
# ---------------------------------------------------------------------------------------------


@numba.njit(**_JIT)
def _rhs(model, t, y, p, aux, on, dy, work):
    """dy = f(t, y) of the arm (`model` 0) or the vessel (1); returns sum_i |tau_i(t)|.

    `aux` holds the arm's R^-1 (4 entries) and eps0 (2) or the vessel's R^-1 (9); `on` is the
    arm's probing flag (ignored by the vessel).
    """
    if model == _ARM:
        tau1, tau2 = _arm_rhs(t, y, p, aux[0:4], aux[4:6], on, dy, work)
        return abs(tau1) + abs(tau2)
    tau0, tau1, tau2 = _vessel_rhs(t, y, p, aux[0:9], dy, work)
    return abs(tau0) + abs(tau1) + abs(tau2)


@numba.njit(**_JIT)
def _error2(model, y):
    """|e|^2 of the tracking error: arm e1 = q_ref - q, vessel e_eta = eta - eta_d."""
    if model == _ARM:
        e1 = y[4] - y[0]
        e2 = y[5] - y[1]
        return e1 * e1 + e2 * e2
    e0 = y[0] - y[6]
    e1 = y[1] - y[7]
    e2 = y[2] - y[8]
    return e0 * e0 + e1 * e1 + e2 * e2


@numba.njit(**_JIT)
def _above(model, y, p, work):
    """The vessel's reset condition, whether lam's smallest eigenvalue is above phi1 (the arm
    has none: True)."""
    if model == _VESSEL:
        return _min_eig_above(y, 33, p[_V_PHI1], work[36:])
    return True


@numba.njit(**_JIT)
def _reset(y, p):
    """lam := phi0 I (4.29)."""
    for i in range(144):
        y[33 + i] = 0.0
    for i in range(12):
        y[33 + 13 * i] = p[_V_PHI0]


# ---------------------------------------------------------------------------------------------
# Integrator pieces
# ---------------------------------------------------------------------------------------------


@numba.njit(**_JIT)
def _initial_step(model, t, y, k1, p, aux, on, interval, rtol, atol, yt, kt, work):
    """Hairer's first-step guess (SciPy's `select_initial_step`, error order 4); one rhs."""
    n = y.size
    d0 = 0.0
    d1 = 0.0
    for i in range(n):
        s = atol + rtol * abs(y[i])
        d0 += (y[i] / s) ** 2
        d1 += (k1[i] / s) ** 2
    d0 = math.sqrt(d0 / n)
    d1 = math.sqrt(d1 / n)
    h0 = 1e-6 if (d0 < 1e-5 or d1 < 1e-5) else 0.01 * d0 / d1
    h0 = min(h0, interval)
    for i in range(n):
        yt[i] = y[i] + h0 * k1[i]
    _rhs(model, t + h0, yt, p, aux, on, kt, work)
    d2 = 0.0
    for i in range(n):
        d2 += ((kt[i] - k1[i]) / (atol + rtol * abs(y[i]))) ** 2
    d2 = math.sqrt(d2 / n) / h0
    if d1 <= 1e-15 and d2 <= 1e-15:
        h1 = max(1e-6, h0 * 1e-3)
    else:
        h1 = (0.01 / max(d1, d2)) ** ERROR_EXPONENT
    return min(100.0 * h0, h1, interval)


@numba.njit(**_JIT)
def _dense(x, h, y, k1, k3, k4, k5, k6, k7, out):
    """out = y(t + x h) from the step's fourth-order interpolant (x in [0, 1])."""
    b1 = x * (P[0, 0] + x * (P[0, 1] + x * (P[0, 2] + x * P[0, 3])))
    b3 = x * (P[2, 0] + x * (P[2, 1] + x * (P[2, 2] + x * P[2, 3])))
    b4 = x * (P[3, 0] + x * (P[3, 1] + x * (P[3, 2] + x * P[3, 3])))
    b5 = x * (P[4, 0] + x * (P[4, 1] + x * (P[4, 2] + x * P[4, 3])))
    b6 = x * (P[5, 0] + x * (P[5, 1] + x * (P[5, 2] + x * P[5, 3])))
    b7 = x * (P[6, 0] + x * (P[6, 1] + x * (P[6, 2] + x * P[6, 3])))
    for i in range(y.size):
        out[i] = y[i] + h * (
            b1 * k1[i] + b3 * k3[i] + b4 * k4[i] + b5 * k5[i] + b6 * k6[i] + b7 * k7[i]
        )


@numba.njit(**_JIT)
def _first_sample_off(p):
    """Index of the first 1 ms sample at which the arm's probing is off (0 without probing).

    A switch-off time within 1e-9 (relative) of a sample time is that sample time, and the
    probing is off there (it is on for t < t_off).
    """
    if p[_A_PROBING] == 0.0:
        return 0
    x = p[_A_TOFF] / SAMPLE_DT
    k = round(x)
    if abs(x - k) <= 1e-9 * max(1.0, abs(x)):
        return max(int(k), 0)
    return max(int(math.ceil(x)), 0)


@numba.njit(**_JIT)
def _trajectory(model, p, aux, y, samples, t_break, on, j_off, reset, rtol, atol, beta, counts):
    """One adaptive Dormand-Prince run from t = 0 (state `y`, overwritten with the final one)
    to `samples` ms; returns (RMSE, E_T, finite).

    `t_break` is a time where the arm's probing switches off (inf if none), `on` the probing
    flag from t = 0 and `j_off` the first sample index with the probing off; `reset` turns
    the vessel's covariance resetting on. `counts` receives the accepted and rejected steps,
    the right-hand sides (all, and those of the samples) and the resets.
    """
    n = y.size
    k1 = np.empty(n)
    k2 = np.empty(n)
    k3 = np.empty(n)
    k4 = np.empty(n)
    k5 = np.empty(n)
    k6 = np.empty(n)
    k7 = np.empty(n)
    yt = np.empty(n)
    ynew = np.empty(n)
    ys = np.empty(n)
    ds = np.empty(n)
    work = np.empty(max(_ARM_WORK, _VESSEL_WORK))
    counts[:] = 0

    t_end = samples * SAMPLE_DT
    t = 0.0
    t_stop = t_break if t_break < t_end else t_end
    above = _above(model, y, p, work) if reset else True

    # Sample 0 is the initial state.
    squared = _error2(model, y)
    energy = _rhs(model, 0.0, y, p, aux, 0 < j_off, ds, work)
    counts[_C_RHS_SAMPLES] += 1
    next_j = 1

    _rhs(model, t, y, p, aux, on, k1, work)
    h = _initial_step(model, t, y, k1, p, aux, on, t_stop - t, rtol, atol, yt, k2, work)
    counts[_C_RHS] += 2
    exponent = ERROR_EXPONENT - 0.75 * beta
    err_prev = 1e-4
    rejected = False
    finite = np.isfinite(squared + energy)
    while finite and t < t_end:
        if counts[_C_ACCEPTED] + counts[_C_REJECTED] >= MAX_STEPS:
            finite = False
            break
        min_step = 10.0 * (np.nextafter(t, np.inf) - t)
        if not h >= min_step:
            finite = False
            break
        last = t + h >= t_stop
        if last:
            h = t_stop - t

        # Stages 2..7 (k7 = f(t + h, y_new), the next step's k1).
        for i in range(n):
            yt[i] = y[i] + h * (A21 * k1[i])
        _rhs(model, t + C2 * h, yt, p, aux, on, k2, work)
        for i in range(n):
            yt[i] = y[i] + h * (A31 * k1[i] + A32 * k2[i])
        _rhs(model, t + C3 * h, yt, p, aux, on, k3, work)
        for i in range(n):
            yt[i] = y[i] + h * (A41 * k1[i] + A42 * k2[i] + A43 * k3[i])
        _rhs(model, t + C4 * h, yt, p, aux, on, k4, work)
        for i in range(n):
            yt[i] = y[i] + h * (A51 * k1[i] + A52 * k2[i] + A53 * k3[i] + A54 * k4[i])
        _rhs(model, t + C5 * h, yt, p, aux, on, k5, work)
        for i in range(n):
            yt[i] = y[i] + h * (A61 * k1[i] + A62 * k2[i] + A63 * k3[i] + A64 * k4[i] + A65 * k5[i])
        t_new = t_stop if last else t + h
        _rhs(model, t_new, yt, p, aux, on, k6, work)
        for i in range(n):
            ynew[i] = y[i] + h * (B1 * k1[i] + B3 * k3[i] + B4 * k4[i] + B5 * k5[i] + B6 * k6[i])
        _rhs(model, t_new, ynew, p, aux, on, k7, work)
        counts[_C_RHS] += 6

        # Error estimate h sum_i E_i k_i in the RMS norm.
        acc = 0.0
        for i in range(n):
            e = h * (E1 * k1[i] + E3 * k3[i] + E4 * k4[i] + E5 * k5[i] + E6 * k6[i] + E7 * k7[i])
            s = atol + rtol * max(abs(y[i]), abs(ynew[i]))
            acc += (e / s) ** 2
        err = math.sqrt(acc / n)

        if not err < 1.0:
            counts[_C_REJECTED] += 1
            rejected = True
            if np.isfinite(err):
                h *= max(MIN_FACTOR, SAFETY * err**-exponent)
            else:
                h *= MIN_FACTOR
            continue

        counts[_C_ACCEPTED] += 1
        if err == 0.0:
            factor = MAX_FACTOR
        else:
            factor = SAFETY * err**-exponent * err_prev**beta
            factor = min(MAX_FACTOR, max(MIN_FACTOR, factor))
        if rejected:
            factor = min(factor, 1.0)
        rejected = False
        err_prev = max(err, 1e-4)
        h_next = h * factor

        # A downward crossing of the reset threshold during the step cuts it at the crossing.
        t_seg = t_new
        x_cut = 1.0
        crossed = False
        if reset:
            now_above = _above(model, ynew, p, work)
            if above and not now_above:
                crossed = True
                lo = 0.0
                hi = 1.0
                tol = 4.0 * 2.220446049250313e-16 * max(1.0, abs(t_new))
                while (hi - lo) * h > tol:
                    mid = 0.5 * (lo + hi)
                    _dense(mid, h, y, k1, k3, k4, k5, k6, k7, ys)
                    if _above(model, ys, p, work):
                        lo = mid
                    else:
                        hi = mid
                x_cut = hi
                t_seg = t + hi * h
            above = now_above

        # Samples in (t, t_seg] from the dense output.
        while next_j <= samples:
            t_j = next_j * SAMPLE_DT
            if t_j > t_seg:
                break
            _dense((t_j - t) / h, h, y, k1, k3, k4, k5, k6, k7, ys)
            squared += _error2(model, ys)
            energy += _rhs(model, t_j, ys, p, aux, next_j < j_off, ds, work)
            counts[_C_RHS_SAMPLES] += 1
            next_j += 1
        if not np.isfinite(squared + energy):
            finite = False
            break

        if crossed:
            _dense(x_cut, h, y, k1, k3, k4, k5, k6, k7, y)
            _reset(y, p)
            counts[_C_RESETS] += 1
            above = _above(model, y, p, work)
            t = t_seg
            _rhs(model, t, y, p, aux, on, k1, work)
            counts[_C_RHS] += 1
        else:
            y[:] = ynew
            t = t_new
            if last and t_stop < t_end:
                # The probing switch-off: restart with the probing off.
                on = False
                t_stop = t_end
                _rhs(model, t, y, p, aux, on, k1, work)
                counts[_C_RHS] += 1
            else:
                k1, k7 = k7, k1
        h = h_next

    counts[_C_RHS] += counts[_C_RHS_SAMPLES]
    if not finite or next_j <= samples or not np.all(np.isfinite(y)):
        return np.nan, np.nan, False
    return math.sqrt(squared / (samples + 1)), energy, True


# ---------------------------------------------------------------------------------------------
# Batches
# ---------------------------------------------------------------------------------------------


@numba.njit(parallel=True, **_JIT)
def _arm_kernel(params, samples, rtol, atol, beta, final, rmse, energy, ok, counts):
    t_end = samples * SAMPLE_DT
    for v in numba.prange(params.shape[0]):
        p = params[v]
        y = final[v]
        _arm_init(p, y)
        ri, eps0 = _arm_setup(p, y)
        aux = np.empty(6)
        aux[0:4] = ri
        aux[4:6] = eps0
        probing = p[_A_PROBING] != 0.0
        t_off = p[_A_TOFF]
        t_break = t_off if (probing and 0.0 < t_off < t_end) else np.inf
        on = probing and t_off > 0.0
        r, e, good = _trajectory(
            _ARM,
            p,
            aux,
            y,
            samples,
            t_break,
            on,
            _first_sample_off(p),
            False,
            rtol,
            atol,
            beta,
            counts[v],
        )
        rmse[v] = r
        energy[v] = e
        ok[v] = good


@numba.njit(parallel=True, **_JIT)
def _vessel_kernel(params, samples, rtol, atol, beta, final, rmse, energy, ok, counts):
    for v in numba.prange(params.shape[0]):
        p = params[v]
        y = final[v]
        _vessel_init(p, y)
        aux = np.empty(9)
        _inverse3(p, _V_R, aux)
        r, e, good = _trajectory(
            _VESSEL,
            p,
            aux,
            y,
            samples,
            np.inf,
            False,
            0,
            p[_V_RESET] != 0.0,
            rtol,
            atol,
            beta,
            counts[v],
        )
        rmse[v] = r
        energy[v] = e
        ok[v] = good


def _samples(t1):
    samples = round(t1 / SAMPLE_DT)
    if not t1 > 0 or abs(samples * SAMPLE_DT - t1) > 1e-9 * max(1.0, t1):
        raise ValueError(f"t1={t1:g} must be a positive whole number of 1 ms samples")
    return samples


def _check_tolerances(rtol, atol, beta):
    if not (rtol > 0 and atol > 0):
        raise ValueError(f"rtol and atol must be positive, got rtol={rtol:g}, atol={atol:g}")
    if not 0.0 <= beta < 0.2:
        raise ValueError(f"beta must be in [0, 0.2), got {beta:g}")


def _run(kernel, params, nstate, t1, rtol, atol, beta):
    samples = _samples(t1)
    _check_tolerances(rtol, atol, beta)
    count = params.shape[0]
    final = np.empty((count, nstate))
    rmse = np.empty(count)
    energy = np.empty(count)
    ok = np.empty(count, dtype=np.bool_)
    counts = np.zeros((count, _NCOUNT), dtype=np.int64)
    kernel(params, samples, float(rtol), float(atol), float(beta), final, rmse, energy, ok, counts)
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
    }


def arm_batch_adaptive(
    params_list: list[dict], t1: float, rtol: float, atol: float, beta: float = 0.0
) -> dict[str, np.ndarray]:
    """Run `len(params_list)` arm variants in parallel, adaptive Dormand-Prince 5(4) to `t1`.

    `params_list` holds `_numba_loops.arm_params()` dicts; `t1` must be a whole number of 1 ms
    samples; `beta` is the controller's PI exponent (0: I controller). Returns what
    `_numba_loops.arm_batch` returns (`rmse`, `energy`, `final_state` (V, 90), `ok`) and per
    variant `num_accepted`, `num_rejected` (steps), `num_rhs` (all right-hand-side
    evaluations), `num_rhs_samples` (the part of them spent on the samples) and `num_resets`
    (always 0).
    """
    params = _pack(params_list, _ARM_SPEC, _ARM_OFFSETS, _ARM_NPARAM, "arm")
    return _run(_arm_kernel, params, ARM_NSTATE, t1, rtol, atol, beta)


def vessel_batch_adaptive(
    params_list: list[dict], t1: float, rtol: float, atol: float, beta: float = 0.0
) -> dict[str, np.ndarray]:
    """Run `len(params_list)` vessel variants in parallel, adaptive Dormand-Prince 5(4) to `t1`.

    Covariance resets are located on the step's dense output (see the module docstring).
    Returns what `_numba_loops.vessel_batch` returns (`rmse`, `energy`, `final_state`
    (V, 180), `ok`, `num_resets`) and `num_accepted`, `num_rejected`, `num_rhs`,
    `num_rhs_samples` as `arm_batch_adaptive` does.
    """
    params = _pack(params_list, _VESSEL_SPEC, _VESSEL_OFFSETS, _VESSEL_NPARAM, "vessel")
    return _run(_vessel_kernel, params, VESSEL_NSTATE, t1, rtol, atol, beta)


def warmup() -> float:
    """Compile both kernels and return the seconds."""
    start = time.perf_counter()
    arm_batch_adaptive([arm_params(), arm_params(controller="tv_rise")], SAMPLE_DT, 1e-6, 1e-6)
    vessel_batch_adaptive([vessel_params(), vessel_params(ndo=False)], SAMPLE_DT, 1e-6, 1e-6)
    return time.perf_counter() - start


__all__ = [
    "MAX_STEPS",
    "arm_batch_adaptive",
    "vessel_batch_adaptive",
    "warmup",
]
