"""Compiled scalar baseline of the thesis's two closed loops: numba, fixed-step classic RK4.

One trajectory per thread, `numba.prange` over the variants of a batch; every right-hand side is
tight scalar float64 code that allocates nothing (work arrays are made once per trajectory).
This is the CPU bar the JAX implementation is measured against; the package never imports it.

It is a hand translation of the independent SciPy reference `tests/scipy_reference.py`: the
same state layouts (arm: 90 entries, vessel: 180), the same parameters, defaults and override
names, the same formulas. Variants differ only in numbers, so each variant's parameters are
packed into one row of a `(variants, parameters)` float64 array before entering numba.

Metrics are accumulated on the fly on the sample grid `0, 1 ms, ..., t1` (both ends), as
`robust_adp.metrics` computes them from a trajectory's samples: RMSE (3.44)
`sqrt(mean_j |e(j)|^2)` of the tracking error (arm: `e1`, vessel: `e_eta`) and E_T (3.45)
`sum_j sum_i |tau_i(j)|` of the plant input (arm: `tau` of (3.29), vessel: `tau` of (4.11)).
A sample at a step boundary is the signal of the first stage of the next step, so sampling
costs one extra right-hand side per run.

The right-hand sides are not smooth: RISE integrates `beta sgn(s)` (a jump whenever s crosses
zero), TV-RISE has `max(|s|, delta)` kinks and the vessel's damping has `|u|, |v|, |r|`.
Fixed-step RK4 is not fourth order across such points, so the observed convergence is lower
and uneven (with `beta = 0` the arm converges at fourth order).

Thesis: eqs. (3.1)-(3.43) (arm), (4.1)-(4.31) (vessel).
"""

import math
import time

import numba
import numpy as np

SAMPLE_DT = 1e-3

_JIT = dict(error_model="numpy", cache=False)

# ---------------------------------------------------------------------------------------------
# Parameter packing
# ---------------------------------------------------------------------------------------------


def _layout(spec):
    offsets, start = {}, 0
    for name, shape in spec:
        size = int(np.prod(shape, dtype=int))
        offsets[name] = (start, shape)
        start += size
    return offsets, start


def _pack(params_list, spec, offsets, size, what):
    if len(params_list) == 0:
        raise ValueError(f"{what}: params_list is empty; pass at least one {what}_params() dict")
    packed = np.empty((len(params_list), size))
    for row, params in zip(packed, params_list, strict=True):
        missing = set(offsets) - set(params)
        if missing:
            raise ValueError(
                f"{what}: missing {sorted(missing)}; build each dict with {what}_params"
            )
        for name, shape in spec:
            start, _ = offsets[name]
            value = np.asarray(params[name], dtype=float)
            if value.shape != shape:
                raise ValueError(f"{what}: {name!r} has shape {value.shape}, expected {shape}")
            row[start : start + value.size] = value.ravel()
    return packed


def _schedule(t1, dt):
    """(number of steps, steps per 1 ms sample) of a run to `t1` with fixed step `dt`."""
    if not dt > 0 or not t1 > 0:
        raise ValueError(f"t1 and dt must be positive, got t1={t1:g}, dt={dt:g}")
    per_sample = round(SAMPLE_DT / dt)
    if per_sample < 1 or abs(per_sample * dt - SAMPLE_DT) > 1e-9 * SAMPLE_DT:
        raise ValueError(f"dt={dt:g} must divide the 1 ms sample step (e.g. 1e-4, 5e-5)")
    samples = round(t1 / SAMPLE_DT)
    if abs(samples * SAMPLE_DT - t1) > 1e-9 * max(1.0, t1):
        raise ValueError(f"t1={t1:g} must be a whole number of 1 ms samples")
    return samples * per_sample, per_sample


@numba.njit(**_JIT)
def _sign(x):
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return 0.0


@numba.njit(**_JIT)
def _break_step(t_break, dt):
    """The step index of a jump time if it lies on the step grid, else -1."""
    x = t_break / dt
    k = round(x)
    if abs(x - k) <= 1e-9 * max(1.0, abs(x)):
        return int(k)
    return -1


# ---------------------------------------------------------------------------------------------
# Chapter 3: 2-DOF robot arm
# ---------------------------------------------------------------------------------------------

# Same values as `tests/scipy_reference.ARM_DEFAULTS` (checked by check_numba_baseline.py).
ARM_DEFAULTS = dict(
    zeta=(5.0, 1.0, 1.0, 1.2, 9.81),
    friction=None,
    a1_22=10.4,
    a1=None,
    controller="rise",
    subtract_initial=True,
    ks=(210.0, 210.0),
    alpha=(9.3, 149.0),
    beta=5.0,
    ks0=(200.0, 200.0),
    g1=0.96,
    d1=0.05,
    a0=(5.0, 80.0),
    g2=1.6,
    d2=2.81,
    alpha_argument="integral",
    Q=((40, 2, -4, 4), (2, 40, 4, -6), (-4, 4, 4, 0), (4, -6, 0, 4)),
    R=((0.25, 0.0), (0.0, 0.25)),
    actor_factor=1.0,
    kc=800.0,
    v=1.0,
    ka1=0.02,
    ka2=2.0,
    lam0=(100, 300, 300, 1, 1, 1, 1, 1),
    Wc0=(0.6, 0.1, 0.7, 0.5, 0.5, 0.5, 0.7, 0.6),
    Wa0=(0.6, 0.2, 0.2, 0.9, 1.0, 1.0, 0.4, 0.2),
    q0=(0.5, 0.0),
    dq0=(0.9, 0.8),
    q_ref0=(0.0, 3.0),
    d_amp=50.0,
    probing=True,
    probe_amp=75.0,
    t_probe_off=25.0,
    method="DOP853",
    rtol=1e-10,
    atol=1e-10,
    solver_options=None,
)
_SOLVER_KEYS = ("method", "rtol", "atol", "solver_options")
ARM_CONTROLLERS = {"rise": 0.0, "tv_rise": 1.0}
ARM_ALPHA_ARGUMENTS = {"integral": 0.0, "s": 1.0}

_ARM_SPEC = (
    ("zeta", (5,)),
    ("a1", (2, 2)),
    ("controller", ()),
    ("subtract_initial", ()),
    ("ks", (2,)),
    ("alpha", (2,)),
    ("beta", ()),
    ("ks0", (2,)),
    ("g1", ()),
    ("d1", ()),
    ("a0", (2,)),
    ("g2", ()),
    ("d2", ()),
    ("alpha_argument", ()),
    ("Q", (4, 4)),
    ("R", (2, 2)),
    ("actor_factor", ()),
    ("kc", ()),
    ("v", ()),
    ("ka1", ()),
    ("ka2", ()),
    ("lam0", (8, 8)),
    ("Wc0", (8,)),
    ("Wa0", (8,)),
    ("q0", (2,)),
    ("dq0", (2,)),
    ("q_ref0", (2,)),
    ("d_amp", ()),
    ("probing", ()),
    ("probe_amp", ()),
    ("t_probe_off", ()),
)
_ARM_OFFSETS, _ARM_NPARAM = _layout(_ARM_SPEC)
_A_ZETA = _ARM_OFFSETS["zeta"][0]
_A_A1 = _ARM_OFFSETS["a1"][0]
_A_CTRL = _ARM_OFFSETS["controller"][0]
_A_SUB0 = _ARM_OFFSETS["subtract_initial"][0]
_A_KS = _ARM_OFFSETS["ks"][0]
_A_ALPHA = _ARM_OFFSETS["alpha"][0]
_A_BETA = _ARM_OFFSETS["beta"][0]
_A_KS0 = _ARM_OFFSETS["ks0"][0]
_A_G1 = _ARM_OFFSETS["g1"][0]
_A_D1 = _ARM_OFFSETS["d1"][0]
_A_A0 = _ARM_OFFSETS["a0"][0]
_A_G2 = _ARM_OFFSETS["g2"][0]
_A_D2 = _ARM_OFFSETS["d2"][0]
_A_ALPHA_ARG = _ARM_OFFSETS["alpha_argument"][0]
_A_Q = _ARM_OFFSETS["Q"][0]
_A_R = _ARM_OFFSETS["R"][0]
_A_AF = _ARM_OFFSETS["actor_factor"][0]
_A_KC = _ARM_OFFSETS["kc"][0]
_A_V = _ARM_OFFSETS["v"][0]
_A_KA1 = _ARM_OFFSETS["ka1"][0]
_A_KA2 = _ARM_OFFSETS["ka2"][0]
_A_LAM0 = _ARM_OFFSETS["lam0"][0]
_A_WC0 = _ARM_OFFSETS["Wc0"][0]
_A_WA0 = _ARM_OFFSETS["Wa0"][0]
_A_Q0 = _ARM_OFFSETS["q0"][0]
_A_DQ0 = _ARM_OFFSETS["dq0"][0]
_A_QREF0 = _ARM_OFFSETS["q_ref0"][0]
_A_DAMP = _ARM_OFFSETS["d_amp"][0]
_A_PROBING = _ARM_OFFSETS["probing"][0]
_A_PAMP = _ARM_OFFSETS["probe_amp"][0]
_A_TOFF = _ARM_OFFSETS["t_probe_off"][0]

ARM_NSTATE = 90  # q, dq, q_ref, rho, sint (2 each), Wc, Wa (8 each), lam (8x8, row-major)
_ARM_WORK = 16  # sigma, lam sigma


def arm_params(**overrides) -> dict:
    """Numeric parameters of the Chapter 3 arm loop, with `scipy_reference.arm_closed_loop`'s
    defaults and override names.

    Strings become codes (`controller`: rise 0, tv_rise 1; `alpha_argument`: integral 0, s 1),
    flags become 0/1, `a1` is the full 2x2 matrix (from `a1_22` unless `a1` is given) and `lam0`
    the full 8x8 matrix. The SciPy solver options (`method`, `rtol`, `atol`, `solver_options`)
    are accepted and ignored. Only `friction=None` (F = 0) is supported.
    """
    unknown = set(overrides) - set(ARM_DEFAULTS)
    if unknown:
        raise TypeError(f"unknown arm options: {sorted(unknown)}")
    p = dict(ARM_DEFAULTS, **overrides)
    if p["friction"] is not None:
        raise ValueError("friction: the numba baseline has F = 0 only; pass friction=None")
    if p["controller"] not in ARM_CONTROLLERS:
        raise ValueError(f"controller must be 'rise' or 'tv_rise', not {p['controller']!r}")
    if p["alpha_argument"] not in ARM_ALPHA_ARGUMENTS:
        raise ValueError(f"alpha_argument must be 'integral' or 's', not {p['alpha_argument']!r}")
    if p["a1"] is None:
        a1 = np.array([[15.6, 10.6], [10.6, float(p["a1_22"])]])
    else:
        a1 = np.asarray(p["a1"], dtype=float)
    lam0 = np.asarray(p["lam0"], dtype=float)
    out = {
        "a1": a1,
        "lam0": np.diag(lam0) if lam0.ndim == 1 else lam0,
        "controller": np.float64(ARM_CONTROLLERS[p["controller"]]),
        "alpha_argument": np.float64(ARM_ALPHA_ARGUMENTS[p["alpha_argument"]]),
        "subtract_initial": np.float64(bool(p["subtract_initial"])),
        "probing": np.float64(bool(p["probing"])),
    }
    for name, _ in _ARM_SPEC:
        if name not in out:
            out[name] = np.asarray(p[name], dtype=float)
    return out


@numba.njit(**_JIT)
def _arm_init(p, y):
    """Initial state (same layout as `scipy_reference.arm_initial_state`)."""
    y[:] = 0.0
    for i in range(2):
        y[i] = p[_A_Q0 + i]
        y[2 + i] = p[_A_DQ0 + i]
        y[4 + i] = p[_A_QREF0 + i]
    for i in range(8):
        y[10 + i] = p[_A_WC0 + i]
        y[18 + i] = p[_A_WA0 + i]
    for i in range(64):
        y[26 + i] = p[_A_LAM0 + i]


@numba.njit(**_JIT)
def _arm_setup(p, y0):
    """R^-1 (row-major) and the constant s(0) term `k0 (Ks(s(0)) + 1) s(0)` of (2.26)/(3.27)."""
    det_r = p[_A_R] * p[_A_R + 3] - p[_A_R + 1] * p[_A_R + 2]
    ri = np.array([p[_A_R + 3], -p[_A_R + 1], -p[_A_R + 2], p[_A_R]]) / det_r
    s0 = np.empty(2)
    s0[0] = (y0[5] - y0[2]) + p[_A_A1] * (y0[4] - y0[0]) + p[_A_A1 + 1] * (y0[5] - y0[1])
    s0[1] = (-y0[4] - y0[3]) + p[_A_A1 + 2] * (y0[4] - y0[0]) + p[_A_A1 + 3] * (y0[5] - y0[1])
    eps0 = np.empty(2)
    for i in range(2):
        if p[_A_CTRL] == 0.0:
            gain = p[_A_KS + i]
        else:
            gain = p[_A_KS0 + i] * max(abs(s0[i]), p[_A_D1]) ** (p[_A_G1] - 1.0)
        eps0[i] = p[_A_SUB0] * (gain + 1.0) * s0[i]
    return ri, eps0


@numba.njit(**_JIT)
def _arm_rhs(t, y, p, ri, eps0, probe, dy, work):
    """Right-hand side of the arm loop; writes `dy` and returns the plant input `tau`.

    Plant (3.1), (3.30) with F = 0; sliding variable (3.3); augmented model A(X), B(X)
    (3.11)-(3.13); basis (3.38) and its Jacobian by hand; actor u = -actor_factor R^-1 B'
    dpsi' Wa (3.21); critic and covariance (3.22)-(3.24); actor law (3.26); RISE (2.26) or
    time-varying RISE (3.27)-(3.28); tau = eps - u + n (3.29), n of (3.43) while `probe`.
    `ri` is R^-1 (row-major) and `eps0` the constant s(0) term of eps.
    """
    z1 = p[_A_ZETA]
    z2 = p[_A_ZETA + 1]
    z3 = p[_A_ZETA + 2]
    z4 = p[_A_ZETA + 3]
    z5 = p[_A_ZETA + 4]
    a11 = p[_A_A1]
    a12 = p[_A_A1 + 1]
    a21 = p[_A_A1 + 2]
    a22 = p[_A_A1 + 3]
    q1 = y[0]
    q2 = y[1]
    dq1 = y[2]
    dq2 = y[3]
    r1 = y[4]
    r2 = y[5]

    # (3.3): q_ref' = S q_ref, e1 = q_ref - q, s = e1' + a1 e1.
    dr1 = r2
    dr2 = -r1
    x1 = r1 - q1
    x2 = r2 - q2
    x3 = (dr1 - dq1) + a11 * x1 + a12 * x2
    x4 = (dr2 - dq2) + a21 * x1 + a22 * x2

    # M(q)^-1 and C(q, q') of (3.30).
    c2 = math.cos(q2)
    s2 = math.sin(q2)
    m11 = z1 + 2.0 * z2 * c2
    m12 = z3 + z2 * c2
    det = m11 * z3 - m12 * m12
    i11 = z3 / det
    i12 = -m12 / det
    i22 = m11 / det
    cs1 = -z2 * s2 * dq2 * x3 - z2 * s2 * (dq1 + dq2) * x4
    cs2 = z2 * s2 * dq1 * x3

    # Drift A(X) (3.12); B(X) = [0; M^-1; 0] (3.13).
    xd0 = -(a11 * x1 + a12 * x2) + x3
    xd1 = -(a21 * x1 + a22 * x2) + x4
    xd2 = -(i11 * cs1 + i12 * cs2)
    xd3 = -(i12 * cs1 + i22 * cs2)
    xd5 = dr2

    # Actor (3.21): only the s-columns of dpsi/dX meet B.
    wa = 18
    g3 = 2.0 * x3 * y[wa + 3] + 2.0 * x3 * c2 * y[wa + 4] + x4 * y[wa + 5] + x4 * c2 * y[wa + 6]
    g4 = x3 * y[wa + 5] + x3 * c2 * y[wa + 6] + 2.0 * x4 * y[wa + 7]
    b1 = i11 * g3 + i12 * g4
    b2 = i12 * g3 + i22 * g4
    af = p[_A_AF]
    u1 = -af * (ri[0] * b1 + ri[1] * b2)
    u2 = -af * (ri[2] * b1 + ri[3] * b2)
    xd2 += i11 * u1 + i12 * u2
    xd3 += i12 * u1 + i22 * u2

    # sigma = dpsi/dX (A + B u) with the Jacobian of (3.38); cos, sin of q2 = qref_2 - e1_2.
    sigma = work[0:8]
    sigma[0] = 2.0 * x1 * xd0
    sigma[1] = x2 * xd0 + x1 * xd1
    sigma[2] = 2.0 * x2 * xd1
    sigma[3] = 2.0 * x3 * xd2
    sigma[4] = 2.0 * x3 * c2 * xd2 + x3 * x3 * s2 * (xd1 - xd5)
    sigma[5] = x4 * xd2 + x3 * xd3
    sigma[6] = x4 * c2 * xd2 + x3 * c2 * xd3 + x3 * x4 * s2 * (xd1 - xd5)
    sigma[7] = 2.0 * x4 * xd3

    # Bellman error (3.22) with Q_T = blkdiag(Q, 0).
    xs = (x1, x2, x3, x4)
    quad = 0.0
    for i in range(4):
        acc = 0.0
        for j in range(4):
            acc += p[_A_Q + 4 * i + j] * xs[j]
        quad += xs[i] * acc
    uru = u1 * (p[_A_R] * u1 + p[_A_R + 1] * u2) + u2 * (p[_A_R + 2] * u1 + p[_A_R + 3] * u2)
    delta = 0.5 * quad + 0.5 * uru
    sig2 = 0.0
    for i in range(8):
        delta += y[10 + i] * sigma[i]
        sig2 += sigma[i] * sigma[i]

    # Critic (3.23), covariance (3.24): lam' = -kc lam sigma sigma' lam / (1 + v sigma'lam sigma).
    ls = work[8:16]
    quad_ls = 0.0
    for i in range(8):
        acc = 0.0
        for j in range(8):
            acc += y[26 + 8 * i + j] * sigma[j]
        ls[i] = acc
        quad_ls += sigma[i] * acc
    gain = p[_A_KC] / (1.0 + p[_A_V] * quad_ls)
    for i in range(8):
        dy[10 + i] = -gain * ls[i] * delta
        gi = -gain * ls[i]
        for j in range(8):
            dy[26 + 8 * i + j] = gi * ls[j]

    # Actor (3.26): dpsi B R^-1 B' dpsi' (Wa - Wc), again through the s-columns only.
    dw3 = y[wa + 3] - y[13]
    dw4 = y[wa + 4] - y[14]
    dw5 = y[wa + 5] - y[15]
    dw6 = y[wa + 6] - y[16]
    dw7 = y[wa + 7] - y[17]
    h3 = 2.0 * x3 * dw3 + 2.0 * x3 * c2 * dw4 + x4 * dw5 + x4 * c2 * dw6
    h4 = x3 * dw5 + x3 * c2 * dw6 + 2.0 * x4 * dw7
    bb1 = i11 * h3 + i12 * h4
    bb2 = i12 * h3 + i22 * h4
    rr1 = ri[0] * bb1 + ri[1] * bb2
    rr2 = ri[2] * bb1 + ri[3] * bb2
    zz1 = i11 * rr1 + i12 * rr2
    zz2 = i12 * rr1 + i22 * rr2
    coef = -p[_A_KA1] / math.sqrt(1.0 + sig2) * delta
    ka2 = p[_A_KA2]
    for i in range(3):
        dy[18 + i] = -ka2 * (y[wa + i] - y[10 + i])
    dy[21] = coef * (2.0 * x3 * zz1) - ka2 * dw3
    dy[22] = coef * (2.0 * x3 * c2 * zz1) - ka2 * dw4
    dy[23] = coef * (x4 * zz1 + x3 * zz2) - ka2 * dw5
    dy[24] = coef * (x4 * c2 * zz1 + x3 * c2 * zz2) - ka2 * dw6
    dy[25] = coef * (2.0 * x4 * zz2) - ka2 * dw7

    # RISE (2.26) or time-varying RISE (3.27)-(3.28), (2.30)-(2.31), elementwise.
    beta = p[_A_BETA]
    if p[_A_CTRL] == 0.0:
        k1 = p[_A_KS] + 1.0
        k2 = p[_A_KS + 1] + 1.0
        eps1 = k1 * x3 - eps0[0] + y[6]
        eps2 = k2 * x4 - eps0[1] + y[7]
        dy[6] = k1 * p[_A_ALPHA] * x3 + beta * _sign(x3)
        dy[7] = k2 * p[_A_ALPHA + 1] * x4 + beta * _sign(x4)
    else:
        g1m = p[_A_G1] - 1.0
        d1 = p[_A_D1]
        g2m = p[_A_G2] - 1.0
        d2 = p[_A_D2]
        if p[_A_ALPHA_ARG] == 0.0:
            arg1 = y[8]
            arg2 = y[9]
        else:
            arg1 = x3
            arg2 = x4
        eps1 = (p[_A_KS0] * max(abs(x3), d1) ** g1m + 1.0) * x3 - eps0[0] + y[6]
        eps2 = (p[_A_KS0 + 1] * max(abs(x4), d1) ** g1m + 1.0) * x4 - eps0[1] + y[7]
        alpha1 = p[_A_A0] * max(abs(arg1), d2) ** g2m
        alpha2 = p[_A_A0 + 1] * max(abs(arg2), d2) ** g2m
        dy[6] = (p[_A_KS0] + 1.0) * alpha1 * x3 + beta * _sign(x3)
        dy[7] = (p[_A_KS0 + 1] + 1.0) * alpha2 * x4 + beta * _sign(x4)

    # Probing (3.43) and the plant input (3.29).
    n1 = 0.0
    n2 = 0.0
    if probe:
        amp = p[_A_PAMP]
        n1 = amp * (
            math.sin(-29.0 * t) ** 2 * math.cos(28.0 * t)
            + math.sin(-19.0 * t) ** 2 * math.cos(22.0 * t)
            + math.sin(20.0 * t) * math.cos(16.0 * t)
        )
        n2 = amp * (
            math.sin(29.0 * t) ** 2 * math.cos(27.0 * t)
            + math.sin(23.0 * t) ** 2 * math.cos(19.0 * t)
            + math.sin(16.0 * t) * math.cos(15.0 * t)
        )
    tau1 = eps1 - u1 + n1
    tau2 = eps2 - u2 + n2

    # Plant (3.1): M q'' = tau - C q' - G - d, d = d_amp [sin t, cos t].
    c12 = math.cos(q1 + q2)
    f1 = tau1 - (-z2 * s2 * dq2 * dq1 - z2 * s2 * (dq1 + dq2) * dq2)
    f1 -= z4 * math.cos(q1) + z5 * c12 + p[_A_DAMP] * math.sin(t)
    f2 = tau2 - z2 * s2 * dq1 * dq1 - z5 * c12 - p[_A_DAMP] * math.cos(t)
    dy[0] = dq1
    dy[1] = dq2
    dy[2] = i11 * f1 + i12 * f2
    dy[3] = i12 * f1 + i22 * f2
    dy[4] = dr1
    dy[5] = dr2
    dy[8] = x3
    dy[9] = x4
    return tau1, tau2


@numba.njit(**_JIT)
def _arm_trajectory(p, nsteps, dt, per_sample, y_final):
    """One fixed-step RK4 run from t = 0; returns (RMSE of e1, E_T, finite)."""
    n = ARM_NSTATE
    y = np.empty(n)
    yt = np.empty(n)
    k1 = np.empty(n)
    k2 = np.empty(n)
    k3 = np.empty(n)
    k4 = np.empty(n)
    work = np.empty(_ARM_WORK)
    _arm_init(p, y)

    ri, eps0 = _arm_setup(p, y)

    # The probing switch-off is a jump: on the step grid, every stage of a step that ends at it
    # sees the signal on (its left limit), as an integration split at the jump would.
    probing = p[_A_PROBING] != 0.0
    t_off = p[_A_TOFF]
    k_off = _break_step(t_off, dt)

    half = 0.5 * dt
    sixth = dt / 6.0
    squared = 0.0
    energy = 0.0
    count = 0
    finite = True
    for step in range(nsteps + 1):
        t = step * dt
        if k_off >= 0:
            on_a = probing and step < k_off
            on_b = on_a
            on_c = on_a
        else:
            on_a = probing and t < t_off
            on_b = probing and t + half < t_off
            on_c = probing and t + dt < t_off
        tau1, tau2 = _arm_rhs(t, y, p, ri, eps0, on_a, k1, work)
        if step % per_sample == 0:
            e1 = y[4] - y[0]
            e2 = y[5] - y[1]
            squared += e1 * e1 + e2 * e2
            energy += abs(tau1) + abs(tau2)
            count += 1
            if not np.isfinite(squared + energy):
                finite = False
                break
        if step == nsteps:
            break
        for i in range(n):
            yt[i] = y[i] + half * k1[i]
        _arm_rhs(t + half, yt, p, ri, eps0, on_b, k2, work)
        for i in range(n):
            yt[i] = y[i] + half * k2[i]
        _arm_rhs(t + half, yt, p, ri, eps0, on_b, k3, work)
        for i in range(n):
            yt[i] = y[i] + dt * k3[i]
        _arm_rhs(t + dt, yt, p, ri, eps0, on_c, k4, work)
        for i in range(n):
            y[i] += sixth * (k1[i] + 2.0 * (k2[i] + k3[i]) + k4[i])
    y_final[:] = y
    if not finite or not np.all(np.isfinite(y)):
        return np.nan, np.nan, False
    return math.sqrt(squared / count), energy, True


@numba.njit(parallel=True, **_JIT)
def _arm_kernel(params, nsteps, dt, per_sample, final, rmse, energy, ok):
    for v in numba.prange(params.shape[0]):
        r, e, good = _arm_trajectory(params[v], nsteps, dt, per_sample, final[v])
        rmse[v] = r
        energy[v] = e
        ok[v] = good


def arm_batch(params_list: list[dict], t1: float, dt: float) -> dict[str, np.ndarray]:
    """Run `len(params_list)` arm variants in parallel, fixed-step RK4 with step `dt` to `t1`.

    `dt` must divide the 1 ms sample step and `t1` be a whole number of samples. Returns
    `rmse` (3.44) of e1 and `energy` (3.45) of tau over the samples, `final_state` (V, 90) in
    `scipy_reference`'s layout and `ok` (all finite). A non-finite variant stops early.
    """
    nsteps, per_sample = _schedule(t1, dt)
    params = _pack(params_list, _ARM_SPEC, _ARM_OFFSETS, _ARM_NPARAM, "arm")
    count = params.shape[0]
    final = np.empty((count, ARM_NSTATE))
    rmse = np.empty(count)
    energy = np.empty(count)
    ok = np.empty(count, dtype=np.bool_)
    _arm_kernel(params, nsteps, float(dt), per_sample, final, rmse, energy, ok)
    return {"rmse": rmse, "energy": energy, "final_state": final, "ok": ok}


# ---------------------------------------------------------------------------------------------
# Chapter 4: 3-DOF surface vessel
# ---------------------------------------------------------------------------------------------

# Same values as `tests/scipy_reference.VESSEL_DEFAULTS`.
VESSEL_DEFAULTS = dict(
    b_eta=0.5,
    Q=np.eye(3),
    R=np.eye(3),
    q_placement="e_nu",
    kc=1.0,
    ka1=1.0,
    ka2=2.0,
    v=5.0,
    phi0=20.0,
    phi1=12.0,
    reset=True,
    Wc0=0.03 * np.ones(12),
    Wa0=0.03 * np.ones(12),
    eta0=(1.0, -9.0, 0.5),
    nu0=(3.0, 3.0, 3.0),
    eta_d0=(0.0, -12.0, 0.0),
    dist_amp=30.0,
    ndo=True,
    p_gain=390.0,
    y0=None,
    method="Radau",
    rtol=1e-9,
    atol=1e-9,
    solver_options=None,
)
VESSEL_Q_PLACEMENTS = {"e_nu": (1.0, 0.0), "e_eta": (0.0, 1.0), "both": (1.0, 1.0)}

_VESSEL_SPEC = (
    ("b_eta", ()),
    ("Q", (3, 3)),
    ("R", (3, 3)),
    ("q_on_e_nu", ()),
    ("q_on_e_eta", ()),
    ("kc", ()),
    ("ka1", ()),
    ("ka2", ()),
    ("v", ()),
    ("phi0", ()),
    ("phi1", ()),
    ("reset", ()),
    ("Wc0", (12,)),
    ("Wa0", (12,)),
    ("eta0", (3,)),
    ("nu0", (3,)),
    ("eta_d0", (3,)),
    ("dist_amp", ()),
    ("ndo", ()),
    ("p_gain", ()),
    ("y0_auto", ()),
    ("y0", (3,)),
)
_VESSEL_OFFSETS, _VESSEL_NPARAM = _layout(_VESSEL_SPEC)
_V_B = _VESSEL_OFFSETS["b_eta"][0]
_V_Q = _VESSEL_OFFSETS["Q"][0]
_V_R = _VESSEL_OFFSETS["R"][0]
_V_QNU = _VESSEL_OFFSETS["q_on_e_nu"][0]
_V_QETA = _VESSEL_OFFSETS["q_on_e_eta"][0]
_V_KC = _VESSEL_OFFSETS["kc"][0]
_V_KA1 = _VESSEL_OFFSETS["ka1"][0]
_V_KA2 = _VESSEL_OFFSETS["ka2"][0]
_V_V = _VESSEL_OFFSETS["v"][0]
_V_PHI0 = _VESSEL_OFFSETS["phi0"][0]
_V_PHI1 = _VESSEL_OFFSETS["phi1"][0]
_V_RESET = _VESSEL_OFFSETS["reset"][0]
_V_WC0 = _VESSEL_OFFSETS["Wc0"][0]
_V_WA0 = _VESSEL_OFFSETS["Wa0"][0]
_V_ETA0 = _VESSEL_OFFSETS["eta0"][0]
_V_NU0 = _VESSEL_OFFSETS["nu0"][0]
_V_ETAD0 = _VESSEL_OFFSETS["eta_d0"][0]
_V_DAMP = _VESSEL_OFFSETS["dist_amp"][0]
_V_NDO = _VESSEL_OFFSETS["ndo"][0]
_V_PG = _VESSEL_OFFSETS["p_gain"][0]
_V_Y0AUTO = _VESSEL_OFFSETS["y0_auto"][0]
_V_Y0 = _VESSEL_OFFSETS["y0"][0]

VESSEL_NSTATE = 180  # eta, nu, eta_d (3 each), Wc, Wa (12 each), lam (12x12), NDO y (3)
_VESSEL_WORK = 36 + 144  # sigma, lam sigma, Wa - Wc, Cholesky factor

# M of (4.25) and its inverse (block diagonal: 1 x 1 surge, 2 x 2 sway-yaw).
_M00 = 20.0
_M11 = 19.0
_M12 = 0.72
_M22 = 2.7
_MDET = _M11 * _M22 - _M12 * _M12
_MI00 = 1.0 / _M00
_MI11 = _M22 / _MDET
_MI12 = -_M12 / _MDET
_MI22 = _M11 / _MDET
# L of (4.31) (= diag(5, 3, 2) M).
_L00 = 100.0
_L11 = 57.0
_L12 = 2.16
_L21 = 1.44
_L22 = 5.4


def vessel_params(**overrides) -> dict:
    """Numeric parameters of the Chapter 4 vessel loop, with `scipy_reference.vessel_closed_loop`'s
    defaults and override names.

    `q_placement` becomes the two flags `q_on_e_nu`, `q_on_e_eta`; `ndo` and `reset` become 0/1;
    `y0=None` becomes `y0_auto = 1` (the NDO state starts at -P(X(0)), so Delta_hat(0) = 0). The
    SciPy solver options are accepted and ignored.
    """
    unknown = set(overrides) - set(VESSEL_DEFAULTS)
    if unknown:
        raise TypeError(f"unknown vessel options: {sorted(unknown)}")
    p = dict(VESSEL_DEFAULTS, **overrides)
    if p["q_placement"] not in VESSEL_Q_PLACEMENTS:
        raise ValueError(f"q_placement must be 'e_nu', 'e_eta' or 'both', not {p['q_placement']!r}")
    q_nu, q_eta = VESSEL_Q_PLACEMENTS[p["q_placement"]]
    out = {
        "q_on_e_nu": np.float64(q_nu),
        "q_on_e_eta": np.float64(q_eta),
        "reset": np.float64(bool(p["reset"])),
        "ndo": np.float64(bool(p["ndo"])),
        "y0_auto": np.float64(p["y0"] is None),
        "y0": np.zeros(3) if p["y0"] is None else np.asarray(p["y0"], dtype=float),
    }
    for name, _ in _VESSEL_SPEC:
        if name not in out:
            out[name] = np.asarray(p[name], dtype=float)
    return out


@numba.njit(**_JIT)
def _vessel_f(u, v, r):
    """f(nu) = C(nu) nu + D(nu) nu of (4.2), (4.25)."""
    au = abs(u)
    av = abs(v)
    ar = abs(r)
    f0 = (-19.0 * v - 0.72 * r) * r + (0.72 + 1.3 * au + 5.8 * u * u) * u
    f1 = 20.0 * u * r + (0.86 + 36.0 * av + 3.0 * ar) * v + (-0.1 - 2.0 * av + 2.0 * ar) * r
    f2 = (19.0 * v + 0.72 * r) * u - 20.0 * u * v
    f2 += (-0.1 - 5.0 * av + 3.0 * ar) * v + (6.0 + 4.0 * av + 4.0 * ar) * r
    return f0, f1, f2


@numba.njit(**_JIT)
def _vessel_init(p, y):
    """Initial state (same layout as `scipy_reference.vessel_initial_state`), lam(0) = phi0 I."""
    y[:] = 0.0
    for i in range(3):
        y[i] = p[_V_ETA0 + i]
        y[3 + i] = p[_V_NU0 + i]
        y[6 + i] = p[_V_ETAD0 + i]
    for i in range(12):
        y[9 + i] = p[_V_WC0 + i]
        y[21 + i] = p[_V_WA0 + i]
        y[33 + 13 * i] = p[_V_PHI0]
    if p[_V_NDO] != 0.0:
        if p[_V_Y0AUTO] != 0.0:
            b = p[_V_B]
            c = math.cos(y[2])
            s = math.sin(y[2])
            w0 = -0.2 * y[7] - b * (y[0] - y[6])
            w1 = 0.2 * y[6] - b * (y[1] - y[7])
            w2 = 0.2 - b * (y[2] - y[8])
            e0 = y[3] - (c * w0 + s * w1)
            e1 = y[4] - (-s * w0 + c * w1)
            e2 = y[5] - w2
            pg = p[_V_PG]
            y[177] = -pg * _L00 * e0
            y[178] = -pg * (_L11 * e1 + _L12 * e2)
            y[179] = -pg * (_L21 * e1 + _L22 * e2)
        else:
            for i in range(3):
                y[177 + i] = p[_V_Y0 + i]


@numba.njit(**_JIT)
def _vessel_rhs(t, y, p, ri, dy, work):
    """Right-hand side of the vessel loop; writes `dy` and returns the plant input `tau`.

    Plant (4.1)-(4.3), (4.25); reference generator h_d (4.5), (4.26); kinematic law (4.8) and
    nu_d' by the chain rule; error system X = [e_nu, e_eta, eta_d] with F(X), G_u (4.16);
    basis (4.30) and its Jacobian by hand; u_r = -1/2 R^-1 G_u' dpsi' Wa (4.21), Bellman error
    (4.22) with the laws (3.23), (3.24), (3.26); NDO (2.35)/(4.23) with Delta_hat = y + P(X),
    P = p_gain L e_nu (4.31), u = -Delta_hat + u_r; tau = u + tau_ff (4.11)-(4.12); disturbance
    (4.27). `ri` is R^-1 (row-major).
    """
    b = p[_V_B]
    nu0 = y[3]
    nu1 = y[4]
    nu2 = y[5]
    ed0 = y[6]
    ed1 = y[7]
    ed2 = y[8]
    c = math.cos(y[2])
    s = math.sin(y[2])
    hd0 = -0.2 * ed1
    hd1 = 0.2 * ed0
    hd2 = 0.2
    # eta' = R(psi) nu (4.1), e_eta (4.6), nu_d = R' (h_d - b_eta e_eta) (4.8), e_nu (4.9).
    etd0 = c * nu0 - s * nu1
    etd1 = s * nu0 + c * nu1
    etd2 = nu2
    x3 = y[0] - ed0
    x4 = y[1] - ed1
    x5 = y[2] - ed2
    w0 = hd0 - b * x3
    w1 = hd1 - b * x4
    w2 = hd2 - b * x5
    nd0 = c * w0 + s * w1
    nd1 = -s * w0 + c * w1
    nd2 = w2
    x0 = nu0 - nd0
    x1 = nu1 - nd1
    x2 = nu2 - nd2
    # nu_d' = r dR'/dpsi w + R' w',  w' = (dh_d/deta_d) h_d - b_eta (R nu - h_d).
    wd0 = -0.2 * hd1 - b * (etd0 - hd0)
    wd1 = 0.2 * hd0 - b * (etd1 - hd1)
    wd2 = -b * (etd2 - hd2)
    ndd0 = nu2 * (-s * w0 + c * w1) + c * wd0 + s * wd1
    ndd1 = nu2 * (-c * w0 - s * w1) - s * wd0 + c * wd1
    ndd2 = wd2

    # Drift F(X) (4.16): its e_nu block is M^-1 (f(nu_d) - f(nu)).
    fd0, fd1, fd2 = _vessel_f(nd0, nd1, nd2)
    fn0, fn1, fn2 = _vessel_f(x0 + nd0, x1 + nd1, x2 + nd2)
    df1 = fd1 - fn1
    df2 = fd2 - fn2
    F0 = _MI00 * (fd0 - fn0)
    F1 = _MI11 * df1 + _MI12 * df2
    F2 = _MI12 * df1 + _MI22 * df2
    F3 = c * x0 - s * x1 - b * x3
    F4 = s * x0 + c * x1 - b * x4
    F5 = x2 - b * x5
    x6 = ed0
    x7 = ed1
    x8 = ed2

    # u_r (4.21): G_u = [M^-1; 0; 0] meets only the e_nu columns of dpsi/dX.
    wa = 21
    g0 = (
        2.0 * x0 * y[wa]
        + x1 * y[wa + 1]
        + x2 * y[wa + 2]
        + 2.0 * x0 * x6 * x6 * y[wa + 6]
        + 2.0 * x0 * x3 * x3 * y[wa + 9]
    )
    g1 = (
        x0 * y[wa + 1]
        + 2.0 * x1 * y[wa + 3]
        + x2 * y[wa + 4]
        + 2.0 * x1 * x7 * x7 * y[wa + 7]
        + 2.0 * x1 * x4 * x4 * y[wa + 10]
    )
    g2 = (
        x0 * y[wa + 2]
        + x1 * y[wa + 4]
        + 2.0 * x2 * y[wa + 5]
        + 2.0 * x2 * x8 * x8 * y[wa + 8]
        + 2.0 * x2 * x5 * x5 * y[wa + 11]
    )
    m0 = _MI00 * g0
    m1 = _MI11 * g1 + _MI12 * g2
    m2 = _MI12 * g1 + _MI22 * g2
    ur0 = -0.5 * (ri[0] * m0 + ri[1] * m1 + ri[2] * m2)
    ur1 = -0.5 * (ri[3] * m0 + ri[4] * m1 + ri[5] * m2)
    ur2 = -0.5 * (ri[6] * m0 + ri[7] * m1 + ri[8] * m2)
    xd0 = F0 + _MI00 * ur0
    xd1 = F1 + _MI11 * ur1 + _MI12 * ur2
    xd2 = F2 + _MI12 * ur1 + _MI22 * ur2

    # sigma = dpsi/dX (F + G_u u_r), basis (4.30); the eta_d block of X' is h_d.
    sigma = work[0:12]
    sigma[0] = 2.0 * x0 * xd0
    sigma[1] = x1 * xd0 + x0 * xd1
    sigma[2] = x2 * xd0 + x0 * xd2
    sigma[3] = 2.0 * x1 * xd1
    sigma[4] = x2 * xd1 + x1 * xd2
    sigma[5] = 2.0 * x2 * xd2
    sigma[6] = 2.0 * x0 * x6 * (x6 * xd0 + x0 * hd0)
    sigma[7] = 2.0 * x1 * x7 * (x7 * xd1 + x1 * hd1)
    sigma[8] = 2.0 * x2 * x8 * (x8 * xd2 + x2 * hd2)
    sigma[9] = 2.0 * x0 * x3 * (x3 * xd0 + x0 * F3)
    sigma[10] = 2.0 * x1 * x4 * (x4 * xd1 + x1 * F4)
    sigma[11] = 2.0 * x2 * x5 * (x5 * xd2 + x2 * F5)

    # Bellman error (4.22): Wc'sigma + X'Q_T X + u_r'R u_r (no 1/2, cost (4.18)).
    e_nu = (x0, x1, x2)
    e_eta = (x3, x4, x5)
    ur = (ur0, ur1, ur2)
    q_nu = 0.0
    q_eta = 0.0
    uru = 0.0
    for i in range(3):
        a_nu = 0.0
        a_eta = 0.0
        a_u = 0.0
        for j in range(3):
            a_nu += p[_V_Q + 3 * i + j] * e_nu[j]
            a_eta += p[_V_Q + 3 * i + j] * e_eta[j]
            a_u += p[_V_R + 3 * i + j] * ur[j]
        q_nu += e_nu[i] * a_nu
        q_eta += e_eta[i] * a_eta
        uru += ur[i] * a_u
    delta = p[_V_QNU] * q_nu + p[_V_QETA] * q_eta + uru
    sig2 = 0.0
    for i in range(12):
        delta += y[9 + i] * sigma[i]
        sig2 += sigma[i] * sigma[i]

    # Critic (3.23) and covariance (3.24).
    ls = work[12:24]
    quad_ls = 0.0
    for i in range(12):
        acc = 0.0
        for j in range(12):
            acc += y[33 + 12 * i + j] * sigma[j]
        ls[i] = acc
        quad_ls += sigma[i] * acc
    gain = p[_V_KC] / (1.0 + p[_V_V] * quad_ls)
    for i in range(12):
        dy[9 + i] = -gain * ls[i] * delta
        gi = -gain * ls[i]
        for j in range(12):
            dy[33 + 12 * i + j] = gi * ls[j]

    # Actor (3.26): dpsi G_u R^-1 G_u' dpsi' (Wa - Wc), through the e_nu columns.
    dw = work[24:36]
    for i in range(12):
        dw[i] = y[wa + i] - y[9 + i]
    h0 = 2.0 * x0 * dw[0] + x1 * dw[1] + x2 * dw[2] + 2.0 * x0 * (x6 * x6 * dw[6] + x3 * x3 * dw[9])
    h1 = (
        x0 * dw[1] + 2.0 * x1 * dw[3] + x2 * dw[4] + 2.0 * x1 * (x7 * x7 * dw[7] + x4 * x4 * dw[10])
    )
    h2 = (
        x0 * dw[2] + x1 * dw[4] + 2.0 * x2 * dw[5] + 2.0 * x2 * (x8 * x8 * dw[8] + x5 * x5 * dw[11])
    )
    m0 = _MI00 * h0
    m1 = _MI11 * h1 + _MI12 * h2
    m2 = _MI12 * h1 + _MI22 * h2
    r0 = ri[0] * m0 + ri[1] * m1 + ri[2] * m2
    r1 = ri[3] * m0 + ri[4] * m1 + ri[5] * m2
    r2 = ri[6] * m0 + ri[7] * m1 + ri[8] * m2
    z0 = _MI00 * r0
    z1 = _MI11 * r1 + _MI12 * r2
    z2 = _MI12 * r1 + _MI22 * r2
    coef = -p[_V_KA1] / math.sqrt(1.0 + sig2) * delta
    ka2 = p[_V_KA2]
    dy[wa] = coef * 2.0 * x0 * z0 - ka2 * dw[0]
    dy[wa + 1] = coef * (x1 * z0 + x0 * z1) - ka2 * dw[1]
    dy[wa + 2] = coef * (x2 * z0 + x0 * z2) - ka2 * dw[2]
    dy[wa + 3] = coef * 2.0 * x1 * z1 - ka2 * dw[3]
    dy[wa + 4] = coef * (x2 * z1 + x1 * z2) - ka2 * dw[4]
    dy[wa + 5] = coef * 2.0 * x2 * z2 - ka2 * dw[5]
    dy[wa + 6] = coef * 2.0 * x0 * x6 * x6 * z0 - ka2 * dw[6]
    dy[wa + 7] = coef * 2.0 * x1 * x7 * x7 * z1 - ka2 * dw[7]
    dy[wa + 8] = coef * 2.0 * x2 * x8 * x8 * z2 - ka2 * dw[8]
    dy[wa + 9] = coef * 2.0 * x0 * x3 * x3 * z0 - ka2 * dw[9]
    dy[wa + 10] = coef * 2.0 * x1 * x4 * x4 * z1 - ka2 * dw[10]
    dy[wa + 11] = coef * 2.0 * x2 * x5 * x5 * z2 - ka2 * dw[11]

    # NDO (2.35)/(4.23): y' = -dP/dX (G_u u + G_d y + G_d P + F), only the e_nu block.
    if p[_V_NDO] != 0.0:
        pg = p[_V_PG]
        yo0 = y[177]
        yo1 = y[178]
        yo2 = y[179]
        P0 = pg * _L00 * x0
        P1 = pg * (_L11 * x1 + _L12 * x2)
        P2 = pg * (_L21 * x1 + _L22 * x2)
        u0 = -(yo0 + P0) + ur0
        u1 = -(yo1 + P1) + ur1
        u2 = -(yo2 + P2) + ur2
        a0 = u0 + yo0 + P0
        a1 = u1 + yo1 + P1
        a2 = u2 + yo2 + P2
        v0 = _MI00 * a0 + F0
        v1 = _MI11 * a1 + _MI12 * a2 + F1
        v2 = _MI12 * a1 + _MI22 * a2 + F2
        dy[177] = -pg * _L00 * v0
        dy[178] = -pg * (_L11 * v1 + _L12 * v2)
        dy[179] = -pg * (_L21 * v1 + _L22 * v2)
    else:
        u0 = ur0
        u1 = ur1
        u2 = ur2
        dy[177] = 0.0
        dy[178] = 0.0
        dy[179] = 0.0

    # tau = u + M nu_d' + f(nu_d) (4.11)-(4.12); Delta (4.27); M nu' = tau + Delta - f(nu) (4.1).
    tau0 = u0 + _M00 * ndd0 + fd0
    tau1 = u1 + _M11 * ndd1 + _M12 * ndd2 + fd1
    tau2 = u2 + _M12 * ndd1 + _M22 * ndd2 + fd2
    amp = p[_V_DAMP]
    dist0 = amp * (4.0 * math.sin(t + 1.2) + 0.5 * etd0)
    dist1 = amp * (0.7 * math.sin(t + 0.5) + 0.5 * etd1)
    dist2 = amp * (0.25 * math.cos(t) + 0.5 * etd2)
    fp0, fp1, fp2 = _vessel_f(nu0, nu1, nu2)
    net0 = tau0 + dist0 - fp0
    net1 = tau1 + dist1 - fp1
    net2 = tau2 + dist2 - fp2
    dy[0] = etd0
    dy[1] = etd1
    dy[2] = etd2
    dy[3] = _MI00 * net0
    dy[4] = _MI11 * net1 + _MI12 * net2
    dy[5] = _MI12 * net1 + _MI22 * net2
    dy[6] = hd0
    dy[7] = hd1
    dy[8] = hd2
    return tau0, tau1, tau2


@numba.njit(**_JIT)
def _min_eig_above(y, offset, threshold, factor):
    """Whether the smallest eigenvalue of sym(lam) exceeds `threshold`: a Cholesky test of
    sym(lam) - threshold I (positive definite iff every eigenvalue is above), no allocation."""
    n = 12
    for i in range(n):
        for j in range(i + 1):
            sym = 0.5 * (y[offset + n * i + j] + y[offset + n * j + i])
            factor[n * i + j] = sym - threshold if i == j else sym
    for j in range(n):
        d = factor[n * j + j]
        for k in range(j):
            d -= factor[n * j + k] * factor[n * j + k]
        if not d > 0.0:
            return False
        d = math.sqrt(d)
        factor[n * j + j] = d
        for i in range(j + 1, n):
            acc = factor[n * i + j]
            for k in range(j):
                acc -= factor[n * i + k] * factor[n * j + k]
            factor[n * i + j] = acc / d
    return True


@numba.njit(**_JIT)
def _inverse3(m, offset, out):
    """Inverse of the row-major 3x3 matrix m[offset:offset + 9] by cofactors."""
    a, b, c = m[offset], m[offset + 1], m[offset + 2]
    d, e, f = m[offset + 3], m[offset + 4], m[offset + 5]
    g, h, k = m[offset + 6], m[offset + 7], m[offset + 8]
    det = a * (e * k - f * h) - b * (d * k - f * g) + c * (d * h - e * g)
    out[0] = (e * k - f * h) / det
    out[1] = (c * h - b * k) / det
    out[2] = (b * f - c * e) / det
    out[3] = (f * g - d * k) / det
    out[4] = (a * k - c * g) / det
    out[5] = (c * d - a * f) / det
    out[6] = (d * h - e * g) / det
    out[7] = (b * g - a * h) / det
    out[8] = (a * e - b * d) / det


@numba.njit(**_JIT)
def _vessel_trajectory(p, nsteps, dt, per_sample, y_final):
    """One fixed-step RK4 run from t = 0; returns (RMSE of e_eta, E_T, finite, resets)."""
    n = VESSEL_NSTATE
    y = np.empty(n)
    yt = np.empty(n)
    k1 = np.empty(n)
    k2 = np.empty(n)
    k3 = np.empty(n)
    k4 = np.empty(n)
    work = np.empty(_VESSEL_WORK)
    factor = work[36:]
    ri = np.empty(9)
    _inverse3(p, _V_R, ri)
    _vessel_init(p, y)

    reset = p[_V_RESET] != 0.0
    phi0 = p[_V_PHI0]
    phi1 = p[_V_PHI1]
    above = _min_eig_above(y, 33, phi1, factor)
    resets = 0

    half = 0.5 * dt
    sixth = dt / 6.0
    squared = 0.0
    energy = 0.0
    count = 0
    finite = True
    for step in range(nsteps + 1):
        t = step * dt
        tau0, tau1, tau2 = _vessel_rhs(t, y, p, ri, k1, work)
        if step % per_sample == 0:
            e0 = y[0] - y[6]
            e1 = y[1] - y[7]
            e2 = y[2] - y[8]
            squared += e0 * e0 + e1 * e1 + e2 * e2
            energy += abs(tau0) + abs(tau1) + abs(tau2)
            count += 1
            if not np.isfinite(squared + energy):
                finite = False
                break
        if step == nsteps:
            break
        for i in range(n):
            yt[i] = y[i] + half * k1[i]
        _vessel_rhs(t + half, yt, p, ri, k2, work)
        for i in range(n):
            yt[i] = y[i] + half * k2[i]
        _vessel_rhs(t + half, yt, p, ri, k3, work)
        for i in range(n):
            yt[i] = y[i] + dt * k3[i]
        _vessel_rhs(t + dt, yt, p, ri, k4, work)
        for i in range(n):
            y[i] += sixth * (k1[i] + 2.0 * (k2[i] + k3[i]) + k4[i])
        if reset:
            # A downward crossing of phi1 during this step resets lam at its end.
            now_above = _min_eig_above(y, 33, phi1, factor)
            if above and not now_above:
                for i in range(144):
                    y[33 + i] = 0.0
                for i in range(12):
                    y[33 + 13 * i] = phi0
                resets += 1
                now_above = _min_eig_above(y, 33, phi1, factor)
            above = now_above
    y_final[:] = y
    if not finite or not np.all(np.isfinite(y)):
        return np.nan, np.nan, False, resets
    return math.sqrt(squared / count), energy, True, resets


@numba.njit(parallel=True, **_JIT)
def _vessel_kernel(params, nsteps, dt, per_sample, final, rmse, energy, ok, resets):
    for v in numba.prange(params.shape[0]):
        r, e, good, count = _vessel_trajectory(params[v], nsteps, dt, per_sample, final[v])
        rmse[v] = r
        energy[v] = e
        ok[v] = good
        resets[v] = count


def vessel_batch(params_list: list[dict], t1: float, dt: float) -> dict[str, np.ndarray]:
    """Run `len(params_list)` vessel variants in parallel, fixed-step RK4 with step `dt` to `t1`.

    Covariance resetting (4.29) the way a fixed-step code does it: after every step, if the
    smallest eigenvalue of sym(lam) has fallen to phi1 or below during it (a Cholesky test of
    lam - phi1 I), lam is set to phi0 I at the end of that step. The SciPy reference locates
    the crossing exactly, so the reset is up to one step late here: an O(dt) error in the
    weights after each reset, which caps the order of convergence at one once a reset happens.

    Returns `rmse` (3.44) of e_eta, `energy` (3.45) of tau, `final_state` (V, 180) in
    `scipy_reference`'s layout, `ok` (all finite) and `num_resets` per variant.
    """
    nsteps, per_sample = _schedule(t1, dt)
    params = _pack(params_list, _VESSEL_SPEC, _VESSEL_OFFSETS, _VESSEL_NPARAM, "vessel")
    count = params.shape[0]
    final = np.empty((count, VESSEL_NSTATE))
    rmse = np.empty(count)
    energy = np.empty(count)
    ok = np.empty(count, dtype=np.bool_)
    resets = np.empty(count, dtype=np.int64)
    _vessel_kernel(params, nsteps, float(dt), per_sample, final, rmse, energy, ok, resets)
    return {
        "rmse": rmse,
        "energy": energy,
        "final_state": final,
        "ok": ok,
        "num_resets": resets,
    }


def warmup() -> float:
    """Compile every kernel (both loops, both controllers' branches) and return the seconds."""
    start = time.perf_counter()
    arm_batch([arm_params(), arm_params(controller="tv_rise")], SAMPLE_DT, SAMPLE_DT)
    vessel_batch([vessel_params(), vessel_params(ndo=False)], SAMPLE_DT, SAMPLE_DT)
    return time.perf_counter() - start


__all__ = [
    "ARM_DEFAULTS",
    "ARM_NSTATE",
    "SAMPLE_DT",
    "VESSEL_DEFAULTS",
    "VESSEL_NSTATE",
    "arm_batch",
    "arm_params",
    "vessel_batch",
    "vessel_params",
    "warmup",
]
