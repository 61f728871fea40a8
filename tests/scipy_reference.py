"""Independent plain NumPy/SciPy reference implementation of the thesis's two closed loops.

This module is a cross-check for the JAX implementation in ``robust_adp``; it deliberately
imports nothing from it and writes every formula out by hand (no autodiff).

Sources: the thesis, chapters 2.2, 3 and 4, with its typos resolved as docs/equations.md's
interpretation choices list them.  Equation numbers below are the thesis's.

* :func:`arm_closed_loop` -- 2-DOF robot arm, RISE / time-varying RISE + actor-critic (Ch. 3).
* :func:`vessel_closed_loop` -- 3-DOF surface vessel, kinematic + feed-forward + actor-critic,
  optionally with the nonlinear disturbance observer (Ch. 4).

Both integrate the *physical* plant (joint angles / vessel pose and velocities) together with
the controller states; the error systems (3.11) and (4.15) are only evaluated from those states.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.integrate import solve_ivp

# ---------------------------------------------------------------------------------------------
# Shared integration driver
# ---------------------------------------------------------------------------------------------


def _integrate(
    rhs,
    y0,
    t_eval,
    breaks=(),
    method="DOP853",
    rtol=1e-10,
    atol=1e-10,
    events=None,
    on_event=None,
    max_events=100000,
    solver_options=None,
):
    """Integrate ``rhs`` from t = 0 to max(t_eval), restarting at ``breaks`` and at terminal events.

    ``breaks`` are known times where the right-hand side jumps (e.g. probing switch-off); the
    integration is split there so no step straddles them.  ``events`` is a terminal event
    function; when it fires, ``on_event(t, y)`` maps the state to the restart state (e.g.
    covariance reset) and the event time is recorded.  Returns (Y at t_eval, event times, nfev).
    """
    t_eval = np.asarray(t_eval, dtype=float)
    if t_eval.ndim != 1 or len(t_eval) == 0:
        raise ValueError("t_eval must be a non-empty 1-D array")
    if np.any(np.diff(t_eval) < 0) or t_eval[0] < 0:
        raise ValueError("t_eval must be sorted and non-negative")
    t_final = float(t_eval[-1])
    opts = dict(solver_options or {})
    Y = np.full((len(t_eval), len(y0)), np.nan)
    filled = np.zeros(len(t_eval), dtype=bool)
    stops = sorted(float(b) for b in breaks if 0.0 < b < t_final) + [t_final]
    t0, y = 0.0, np.array(y0, dtype=float)
    # Points exactly at t = 0 are the initial state.
    at0 = t_eval == 0.0
    Y[at0] = y
    filled |= at0
    event_times = []
    nfev = 0
    for t_stop in stops:
        while t0 < t_stop:
            sol = solve_ivp(
                rhs,
                (t0, t_stop),
                y,
                method=method,
                rtol=rtol,
                atol=atol,
                dense_output=True,
                events=events,
                **opts,
            )
            nfev += sol.nfev
            if sol.status == -1:
                raise RuntimeError(f"solve_ivp failed at t={sol.t[-1]}: {sol.message}")
            t_end = float(sol.t[-1])
            mask = (~filled) & (t_eval > t0) & (t_eval <= t_end)
            if mask.any():
                Y[mask] = sol.sol(t_eval[mask]).T
                filled |= mask
            y = sol.y[:, -1].copy()
            t0 = t_end
            if sol.status == 1:  # terminal event
                event_times.append(t_end)
                if len(event_times) > max_events:
                    raise RuntimeError("too many events")
                y = on_event(t_end, y)
    assert filled.all()
    return Y, np.array(event_times), nfev


# ---------------------------------------------------------------------------------------------
# Chapter 3: 2-DOF robot arm
# ---------------------------------------------------------------------------------------------

S_REF = np.array([[0.0, 1.0], [-1.0, 0.0]])  # q_ref' = S q_ref for q_ref = [3 sin t, 3 cos t]

ARM_DEFAULTS = dict(
    zeta=(5.0, 1.0, 1.0, 1.2, 9.81),  # (3.31), zeta5 = g
    friction=None,  # callable dq -> F(dq); None means F = 0 (not given in the thesis)
    a1_22=10.4,  # (3.33) prints 10.6; 10.4 makes (3.39) solve the HJB exactly (docs/equations.md)
    a1=None,  # full 2x2 override of a1 (takes precedence over a1_22)
    controller="rise",  # "rise" (2.26) or "tv_rise" (3.27)-(3.28)
    subtract_initial=True,  # keep the -(ks+1) s(0) term of (2.26)/(3.27)
    ks=(210.0, 210.0),
    alpha=(9.3, 149.0),
    beta=5.0,  # (3.34)
    ks0=(200.0, 200.0),
    g1=0.96,
    d1=0.05,
    a0=(5.0, 80.0),
    g2=1.6,
    d2=2.81,  # (3.35)
    alpha_argument="integral",  # argument of alpha(.) in (2.31): "integral" of s or "s"
    Q=((40, 2, -4, 4), (2, 40, 4, -6), (-4, 4, 4, 0), (4, -6, 0, 4)),  # (3.32)
    R=((0.25, 0.0), (0.0, 0.25)),  # (3.32)
    actor_factor=1.0,  # u = -actor_factor R^-1 B' dpsi' Wa; 0.5 is the printed (3.21)
    kc=800.0,
    v=1.0,
    ka1=0.02,
    ka2=2.0,  # (3.36)
    lam0=(100, 300, 300, 1, 1, 1, 1, 1),  # (3.40), diagonal (or a full 8x8)
    Wc0=(0.6, 0.1, 0.7, 0.5, 0.5, 0.5, 0.7, 0.6),  # (3.41)
    Wa0=(0.6, 0.2, 0.2, 0.9, 1.0, 1.0, 0.4, 0.2),  # (3.41)
    q0=(0.5, 0.0),
    dq0=(0.9, 0.8),  # (3.42)
    q_ref0=(0.0, 3.0),  # q_ref(0) for [3 sin t, 3 cos t]
    d_amp=50.0,  # d = d_amp [sin t, cos t]
    probing=True,
    probe_amp=75.0,
    t_probe_off=25.0,  # (3.43)
    method="DOP853",
    rtol=1e-10,
    atol=1e-10,
    solver_options=None,
)

# State layout of the arm ODE (90 entries).
ARM_SLICES = dict(
    q=slice(0, 2),
    dq=slice(2, 4),
    q_ref=slice(4, 6),
    rho=slice(6, 8),
    sint=slice(8, 10),
    Wc=slice(10, 18),
    Wa=slice(18, 26),
    lam=slice(26, 90),
)
ARM_NSTATE = 90


def arm_M(q, zeta):
    """Inertia matrix M(q) of (3.30)."""
    z1, z2, z3 = zeta[0], zeta[1], zeta[2]
    c2 = np.cos(q[1])
    return np.array([[z1 + 2 * z2 * c2, z3 + z2 * c2], [z3 + z2 * c2, z3]])


def arm_C(q, dq, zeta):
    """Coriolis/centripetal matrix C(q, q') of (3.30)."""
    z2 = zeta[1]
    s2 = np.sin(q[1])
    return np.array([[-z2 * s2 * dq[1], -z2 * s2 * (dq[0] + dq[1])], [z2 * s2 * dq[0], 0.0]])


def arm_G(q, zeta):
    """Gravity vector G(q) of (3.30)."""
    z4, z5 = zeta[3], zeta[4]
    return np.array([z4 * np.cos(q[0]) + z5 * np.cos(q[0] + q[1]), z5 * np.cos(q[0] + q[1])])


def arm_probing(t, amp=75.0):
    """Exploratory signal n(t) of (3.43) (without the switch-off)."""
    n1 = amp * (
        np.sin(-29 * t) ** 2 * np.cos(28 * t)
        + np.sin(-19 * t) ** 2 * np.cos(22 * t)
        + np.sin(20 * t) * np.cos(16 * t)
    )
    n2 = amp * (
        np.sin(29 * t) ** 2 * np.cos(27 * t)
        + np.sin(23 * t) ** 2 * np.cos(19 * t)
        + np.sin(16 * t) * np.cos(15 * t)
    )
    return np.array([n1, n2])


def arm_AB(X, a1, zeta):
    """Drift A(X) (3.12) and input matrix B(X) (3.13) of the augmented system (3.11).

    X = [e1 (2), s (2), q_ref (2)], with q = q_ref - e1 and q' = S q_ref + a1 e1 - s.
    The q_ref' / q_ref'' blocks of (3.12) are functions of q_ref (q_ref' = S q_ref), so the
    reference block of X is just q_ref with dynamics S q_ref.
    """
    e1, s, qr = X[0:2], X[2:4], X[4:6]
    q = qr - e1
    dq = S_REF @ qr + a1 @ e1 - s
    Minv = np.linalg.inv(arm_M(q, zeta))
    A = np.concatenate([-a1 @ e1 + s, -Minv @ (arm_C(q, dq, zeta) @ s), S_REF @ qr])
    B = np.zeros((6, 2))
    B[2:4, :] = Minv
    return A, B


def arm_psi(X):
    """Basis (3.38): [x1^2, x1x2, x2^2, x3^2, x3^2 c, x3x4, x3x4 c, x4^2], c = cos(X6 - X2)."""
    x1, x2, x3, x4 = X[0], X[1], X[2], X[3]
    c = np.cos(X[5] - X[1])
    return np.array(
        [x1 * x1, x1 * x2, x2 * x2, x3 * x3, x3 * x3 * c, x3 * x4, x3 * x4 * c, x4 * x4]
    )


def arm_dpsi(X):
    """Hand-written 8x6 Jacobian of (3.38) w.r.t. X = [e1_1, e1_2, s_1, s_2, qref_1, qref_2].

    q2 = qref_2 - e1_2, so d cos(q2)/d e1_2 = +sin q2 and d cos(q2)/d qref_2 = -sin q2.
    """
    x1, x2, x3, x4 = X[0], X[1], X[2], X[3]
    q2 = X[5] - X[1]
    c, sn = np.cos(q2), np.sin(q2)
    J = np.zeros((8, 6))
    J[0, 0] = 2 * x1
    J[1, 0] = x2
    J[1, 1] = x1
    J[2, 1] = 2 * x2
    J[3, 2] = 2 * x3
    J[4, 2] = 2 * x3 * c
    J[4, 1] = x3 * x3 * sn
    J[4, 5] = -x3 * x3 * sn
    J[5, 2] = x4
    J[5, 3] = x3
    J[6, 2] = x4 * c
    J[6, 3] = x3 * c
    J[6, 1] = x3 * x4 * sn
    J[6, 5] = -x3 * x4 * sn
    J[7, 3] = 2 * x4
    return J


def _arm_a1(p):
    if p["a1"] is not None:
        return np.asarray(p["a1"], dtype=float)
    return np.array([[15.6, 10.6], [10.6, float(p["a1_22"])]])


def _arm_QT(p):
    QT = np.zeros((6, 6))
    QT[:4, :4] = np.asarray(p["Q"], dtype=float)
    return QT


def _arm_actor_critic(X, Wc, Wa, lam, a1, p):
    """Actor output u (3.21) and the critic/actor/covariance derivatives (3.22)-(3.26).

    u = -actor_factor R^-1 B' dpsi' Wa; sigma = dpsi (A + B u);
    delta = Wc'sigma + 1/2 X'Q_T X + 1/2 u'R u                                  (3.22)
    Wc' = -kc lam sigma delta / (1 + v sigma'lam sigma)                          (3.23)
    lam' = -kc lam sigma sigma' lam / (1 + v sigma'lam sigma)   (3.24, typo fixed)
    Wa' = -ka1/sqrt(1+sigma'sigma) dpsi B R^-1 B' dpsi' (Wa - Wc) delta - ka2 (Wa - Wc)  (3.26)
    """
    zeta = p["zeta"]
    R = np.asarray(p["R"], dtype=float)
    Rinv = np.linalg.inv(R)
    QT = _arm_QT(p)
    A, B = arm_AB(X, a1, zeta)
    J = arm_dpsi(X)
    u = -p["actor_factor"] * Rinv @ B.T @ J.T @ Wa
    sigma = J @ (A + B @ u)
    delta = Wc @ sigma + 0.5 * X @ QT @ X + 0.5 * u @ R @ u
    lam_sigma = lam @ sigma
    denom = 1.0 + p["v"] * sigma @ lam_sigma
    dWc = -p["kc"] * lam_sigma * delta / denom
    dlam = -p["kc"] * np.outer(lam_sigma, lam_sigma) / denom  # lam symmetric
    Gbar = J @ B @ Rinv @ B.T @ J.T
    dWa = -p["ka1"] / np.sqrt(1.0 + sigma @ sigma) * Gbar @ (Wa - Wc) * delta - p["ka2"] * (Wa - Wc)
    return u, dWc, dWa, dlam, delta


def arm_hjb_residual(
    X,
    W,
    a1=None,
    actor_factor=1.0,
    zeta=ARM_DEFAULTS["zeta"],
    Q=ARM_DEFAULTS["Q"],
    R=ARM_DEFAULTS["R"],
):
    """Bellman/HJB residual delta (3.22) at Wc = Wa = W for the augmented state X (6,).

    ``a1`` may be a 2x2 matrix, a scalar (the a1_22 entry), or None (a1_22 = 10.4).
    With W = (3.39), a1_22 = 10.4 and actor_factor = 1 this vanishes identically.
    """
    if a1 is None:
        a1 = ARM_DEFAULTS["a1_22"]
    a1 = np.asarray(a1, dtype=float)
    if a1.ndim == 0:
        a1 = np.array([[15.6, 10.6], [10.6, float(a1)]])
    p = dict(ARM_DEFAULTS, zeta=zeta, Q=Q, R=R, actor_factor=actor_factor)
    W = np.asarray(W, dtype=float)
    _, _, _, _, delta = _arm_actor_critic(np.asarray(X, float), W, W, np.eye(8), a1, p)
    return delta


def _arm_rise(s, s0, rho, sint, p):
    """RISE estimate eps of f + d and rho'.

    rise    (2.26): eps = (ks+1)(s - s0) + rho,  rho' = (ks+1) alpha s + beta sgn(s).
    tv_rise (3.27)-(3.28), (2.30)-(2.31), elementwise:
        eps = (Ks(s)+1) s - (Ks(s0)+1) s0 + rho,  rho' = (ks0+1) alpha(arg) s + beta sgn(s),
        Ks(x) = ks0 |x|^(g1-1) (|x| > d1) else ks0 d1^(g1-1),
        alpha(x) = a0 |x|^(g2-1) (|x| > d2) else a0 d2^(g2-1),
        arg = integral of s ("integral") or s ("s").
    """
    k0 = 1.0 if p["subtract_initial"] else 0.0
    beta = p["beta"]
    if p["controller"] == "rise":
        ks = np.asarray(p["ks"], dtype=float)
        alpha = np.asarray(p["alpha"], dtype=float)
        eps = (ks + 1) * (s - k0 * s0) + rho
        drho = (ks + 1) * alpha * s + beta * np.sign(s)
    elif p["controller"] == "tv_rise":
        ks0 = np.asarray(p["ks0"], dtype=float)
        a0 = np.asarray(p["a0"], dtype=float)
        g1, d1, g2, d2 = p["g1"], p["d1"], p["g2"], p["d2"]

        # (2.30)/(2.31): the gain saturates at the value reached at |x| = delta, so each
        # case split equals  gain0 * max(|x|, delta)^(gamma - 1).
        def Ks(x):
            return ks0 * np.maximum(np.abs(x), d1) ** (g1 - 1)

        def alpha_fn(x):
            return a0 * np.maximum(np.abs(x), d2) ** (g2 - 1)

        if p["alpha_argument"] == "integral":
            arg = sint
        elif p["alpha_argument"] == "s":
            arg = s
        else:
            raise ValueError(
                f"alpha_argument must be 'integral' or 's', not {p['alpha_argument']!r}"
            )
        eps = (Ks(s) + 1) * s - k0 * (Ks(s0) + 1) * s0 + rho
        drho = (ks0 + 1) * alpha_fn(arg) * s + beta * np.sign(s)
    else:
        raise ValueError(f"controller must be 'rise' or 'tv_rise', not {p['controller']!r}")
    return eps, drho


def _arm_signals(t, y, s0, a1, p):
    """Everything the arm loop computes at (t, y): returns a dict of signals and derivatives."""
    zeta = p["zeta"]
    q, dq, qr = y[ARM_SLICES["q"]], y[ARM_SLICES["dq"]], y[ARM_SLICES["q_ref"]]
    rho, sint = y[ARM_SLICES["rho"]], y[ARM_SLICES["sint"]]
    Wc, Wa = y[ARM_SLICES["Wc"]], y[ARM_SLICES["Wa"]]
    lam = y[ARM_SLICES["lam"]].reshape(8, 8)
    dqr = S_REF @ qr
    e1 = qr - q  # (3.3)
    s = (dqr - dq) + a1 @ e1  # (3.3)
    X = np.concatenate([e1, s, qr])
    u, dWc, dWa, dlam, delta = _arm_actor_critic(X, Wc, Wa, lam, a1, p)
    eps, drho = _arm_rise(s, s0, rho, sint, p)
    n = arm_probing(t, p["probe_amp"]) if (p["probing"] and t < p["t_probe_off"]) else np.zeros(2)
    tau = eps - u + n  # (3.29)
    d = p["d_amp"] * np.array([np.sin(t), np.cos(t)])
    F = np.zeros(2) if p["friction"] is None else np.asarray(p["friction"](dq), dtype=float)
    # Plant (3.1): M q'' = tau - C q' - G - F - d
    ddq = np.linalg.solve(arm_M(q, zeta), tau - arm_C(q, dq, zeta) @ dq - arm_G(q, zeta) - F - d)
    return dict(
        e1=e1,
        s=s,
        X=X,
        u=u,
        tau=tau,
        eps=eps,
        n=n,
        delta=delta,
        ddq=ddq,
        dqr=dqr,
        drho=drho,
        dWc=dWc,
        dWa=dWa,
        dlam=dlam,
    )


def arm_initial_state(p=None):
    """Initial ODE state (90,) and s(0) of the arm loop with parameters ``p`` (None: defaults)."""
    p = dict(ARM_DEFAULTS, **(p or {}))
    a1 = _arm_a1(p)
    y0 = np.zeros(ARM_NSTATE)
    y0[ARM_SLICES["q"]] = p["q0"]
    y0[ARM_SLICES["dq"]] = p["dq0"]
    y0[ARM_SLICES["q_ref"]] = p["q_ref0"]
    y0[ARM_SLICES["Wc"]] = p["Wc0"]
    y0[ARM_SLICES["Wa"]] = p["Wa0"]
    lam0 = np.asarray(p["lam0"], dtype=float)
    y0[ARM_SLICES["lam"]] = (np.diag(lam0) if lam0.ndim == 1 else lam0).ravel()
    qr0, q0, dq0 = y0[ARM_SLICES["q_ref"]], y0[ARM_SLICES["q"]], y0[ARM_SLICES["dq"]]
    s0 = (S_REF @ qr0 - dq0) + a1 @ (qr0 - q0)
    return y0, s0


def _arm_parameters(overrides):
    unknown = set(overrides) - set(ARM_DEFAULTS)
    if unknown:
        raise TypeError(f"unknown arm options: {sorted(unknown)}")
    p = dict(ARM_DEFAULTS, **overrides)
    p["zeta"] = tuple(float(z) for z in p["zeta"])
    return p


def _arm_rhs(t, y, s0, a1, p):
    sig = _arm_signals(t, y, s0, a1, p)
    dy = np.empty_like(y)
    dy[ARM_SLICES["q"]] = y[ARM_SLICES["dq"]]
    dy[ARM_SLICES["dq"]] = sig["ddq"]
    dy[ARM_SLICES["q_ref"]] = sig["dqr"]
    dy[ARM_SLICES["rho"]] = sig["drho"]
    dy[ARM_SLICES["sint"]] = sig["s"]
    dy[ARM_SLICES["Wc"]] = sig["dWc"]
    dy[ARM_SLICES["Wa"]] = sig["dWa"]
    dy[ARM_SLICES["lam"]] = sig["dlam"].ravel()
    return dy


def arm_vector_field(t, y, s0, **overrides):
    """The arm loop's right-hand side at any ``(t, y)`` (90 entries, ``ARM_SLICES``), for the
    initial sliding variable ``s0`` that the RISE estimate subtracts. Overrides: ``ARM_DEFAULTS``.
    """
    p = _arm_parameters(overrides)
    return _arm_rhs(float(t), np.asarray(y, dtype=float), np.asarray(s0, float), _arm_a1(p), p)


def arm_closed_loop(t_eval, **overrides):
    """Simulate the Chapter 3 arm loop (3.1), (3.3), (3.21)-(3.29) and return signals at t_eval.

    Keyword overrides: see ``ARM_DEFAULTS``.  Returns a dict of arrays: t, q, dq, q_ref, rho,
    sint (integral of s), Wc, Wa, lam (N,8,8), tau, e1, s, u, eps, n, delta (Bellman error),
    plus ``nfev`` and ``wall_s``.
    """
    p = _arm_parameters(overrides)
    a1 = _arm_a1(p)
    y0, s0 = arm_initial_state(p)

    def rhs(t, y):
        return _arm_rhs(t, y, s0, a1, p)

    t_eval = np.asarray(t_eval, dtype=float)
    breaks = [p["t_probe_off"]] if p["probing"] else []
    t_start = time.perf_counter()
    Y, _, nfev = _integrate(
        rhs,
        y0,
        t_eval,
        breaks=breaks,
        method=p["method"],
        rtol=p["rtol"],
        atol=p["atol"],
        solver_options=p["solver_options"],
    )
    wall = time.perf_counter() - t_start

    out = {k: Y[:, sl] for k, sl in ARM_SLICES.items() if k != "lam"}
    out["lam"] = Y[:, ARM_SLICES["lam"]].reshape(-1, 8, 8)
    sigs = [_arm_signals(t, y, s0, a1, p) for t, y in zip(t_eval, Y, strict=True)]
    for k in ("tau", "e1", "s", "u", "eps", "n"):
        out[k] = np.array([sg[k] for sg in sigs])
    out["delta"] = np.array([sg["delta"] for sg in sigs])
    out["t"] = t_eval.copy()
    out["s0"] = s0
    out["nfev"] = nfev
    out["wall_s"] = wall
    return out


# ---------------------------------------------------------------------------------------------
# Chapter 4: 3-DOF surface vessel
# ---------------------------------------------------------------------------------------------

V_M = np.array([[20.0, 0.0, 0.0], [0.0, 19.0, 0.72], [0.0, 0.72, 2.7]])  # (4.25)
V_L = np.array([[100.0, 0.0, 0.0], [0.0, 57.0, 2.16], [0.0, 1.44, 5.4]])  # (4.31)
V_DHD = np.array([[0.0, -0.2, 0.0], [0.2, 0.0, 0.0], [0.0, 0.0, 0.0]])  # d h_d / d eta_d

VESSEL_DEFAULTS = dict(
    b_eta=0.5,  # (4.29)
    Q=np.eye(3),
    R=np.eye(3),  # (4.29)
    q_placement="e_nu",  # where Q sits in Q_T (4.19): "e_nu", "e_eta" or "both"
    kc=1.0,
    ka1=1.0,
    ka2=2.0,
    v=5.0,  # (4.29)
    phi0=20.0,
    phi1=12.0,
    reset=True,  # covariance resetting (4.29), lam(0) = phi0 I
    Wc0=0.03 * np.ones(12),
    Wa0=0.03 * np.ones(12),  # (4.28)
    eta0=(1.0, -9.0, 0.5),
    nu0=(3.0, 3.0, 3.0),  # (4.28)
    eta_d0=(0.0, -12.0, 0.0),  # (4.26) at t = 0
    dist_amp=30.0,  # (4.27)
    ndo=True,
    p_gain=390.0,  # (4.31)
    y0=None,  # NDO internal state at 0; None -> -P(X(0)) so that Delta_hat(0) = 0
    method="Radau",
    rtol=1e-9,
    atol=1e-9,
    solver_options=None,
)

# State layout of the vessel ODE (180 entries).
VESSEL_SLICES = dict(
    eta=slice(0, 3),
    nu=slice(3, 6),
    eta_d=slice(6, 9),
    Wc=slice(9, 21),
    Wa=slice(21, 33),
    lam=slice(33, 177),
    y=slice(177, 180),
)
VESSEL_NSTATE = 180


def vessel_R(psi):
    """Rotation matrix R(psi) of (4.3)."""
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def vessel_dRT(psi):
    """d R(psi)^T / d psi."""
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[-s, c, 0.0], [-c, -s, 0.0], [0.0, 0.0, 0.0]])


def vessel_C(nu):
    """Coriolis matrix C(nu) of (4.25)."""
    u, v, r = nu
    return np.array(
        [[0.0, 0.0, -19 * v - 0.72 * r], [0.0, 0.0, 20 * u], [19 * v + 0.72 * r, -20 * u, 0.0]]
    )


def vessel_D(nu):
    """Damping matrix D(nu) of (4.25)."""
    u, v, r = nu
    return np.array(
        [
            [0.72 + 1.3 * abs(u) + 5.8 * u * u, 0.0, 0.0],
            [0.0, 0.86 + 36 * abs(v) + 3 * abs(r), -0.1 - 2 * abs(v) + 2 * abs(r)],
            [0.0, -0.1 - 5 * abs(v) + 3 * abs(r), 6 + 4 * abs(v) + 4 * abs(r)],
        ]
    )


def vessel_f(nu):
    """f(nu) = C(nu) nu + D(nu) nu, (4.2) with g = 0."""
    return vessel_C(nu) @ nu + vessel_D(nu) @ nu


def vessel_hd(eta_d):
    """Autonomous reference generator h_d (4.5) for (4.26): [-0.2 eta_d2, 0.2 eta_d1, 0.2]."""
    return np.array([-0.2 * eta_d[1], 0.2 * eta_d[0], 0.2])


def vessel_nu_d(eta, eta_d, b_eta=0.5):
    """Kinematic law (4.8): nu_d = R(psi)^T (h_d(eta_d) - b_eta e_eta)."""
    return vessel_R(eta[2]).T @ (vessel_hd(eta_d) - b_eta * (eta - eta_d))


def vessel_nu_d_dot(eta, nu, eta_d, b_eta=0.5):
    """Hand-written chain rule for d/dt nu_d along the plant (eta' = R nu, eta_d' = h_d).

    nu_d = R^T(psi) w, w = h_d(eta_d) - b_eta e_eta:
    nu_d' = psi' dR^T/dpsi w + R^T w',  psi' = r,
    w' = (dh_d/deta_d) h_d(eta_d) - b_eta (R nu - h_d(eta_d)).
    """
    psi = eta[2]
    hd = vessel_hd(eta_d)
    w = hd - b_eta * (eta - eta_d)
    w_dot = V_DHD @ hd - b_eta * (vessel_R(psi) @ nu - hd)
    return nu[2] * vessel_dRT(psi) @ w + vessel_R(psi).T @ w_dot


def vessel_F(X, b_eta=0.5):
    """Drift F(X) of (4.16), X = [e_nu, e_eta, eta_d]; nu_d and psi are expressed from X."""
    e_nu, e_eta, eta_d = X[0:3], X[3:6], X[6:9]
    psi = e_eta[2] + eta_d[2]
    hd = vessel_hd(eta_d)
    nu_d = vessel_R(psi).T @ (hd - b_eta * e_eta)
    Minv = np.linalg.inv(V_M)
    return np.concatenate(
        [
            Minv @ vessel_f(nu_d) - Minv @ vessel_f(e_nu + nu_d),
            vessel_R(psi) @ e_nu - b_eta * e_eta,
            hd,
        ]
    )


def vessel_Gu():
    """G_u = G_d = [M^-1; 0; 0] (9x3), (4.16)."""
    G = np.zeros((9, 3))
    G[0:3, :] = np.linalg.inv(V_M)
    return G


def vessel_psi(X):
    """Basis (4.30) (1-based X1..X9):
    [X1^2, X1X2, X1X3, X2^2, X2X3, X3^2,
     X1^2X7^2, X2^2X8^2, X3^2X9^2, X1^2X4^2, X2^2X5^2, X3^2X6^2].
    """
    x = X
    return np.array(
        [
            x[0] ** 2,
            x[0] * x[1],
            x[0] * x[2],
            x[1] ** 2,
            x[1] * x[2],
            x[2] ** 2,
            x[0] ** 2 * x[6] ** 2,
            x[1] ** 2 * x[7] ** 2,
            x[2] ** 2 * x[8] ** 2,
            x[0] ** 2 * x[3] ** 2,
            x[1] ** 2 * x[4] ** 2,
            x[2] ** 2 * x[5] ** 2,
        ]
    )


def vessel_dpsi(X):
    """Hand-written 12x9 Jacobian of the basis (4.30)."""
    x = X
    J = np.zeros((12, 9))
    J[0, 0] = 2 * x[0]
    J[1, 0], J[1, 1] = x[1], x[0]
    J[2, 0], J[2, 2] = x[2], x[0]
    J[3, 1] = 2 * x[1]
    J[4, 1], J[4, 2] = x[2], x[1]
    J[5, 2] = 2 * x[2]
    # Xi^2 Xj^2 terms: (row, i, j) with 0-based indices
    for row, i, j in ((6, 0, 6), (7, 1, 7), (8, 2, 8), (9, 0, 3), (10, 1, 4), (11, 2, 5)):
        J[row, i] = 2 * x[i] * x[j] ** 2
        J[row, j] = 2 * x[i] ** 2 * x[j]
    return J


def _vessel_QT(p):
    Q = np.asarray(p["Q"], dtype=float)
    QT = np.zeros((9, 9))
    if p["q_placement"] in ("e_nu", "both"):
        QT[0:3, 0:3] = Q
    if p["q_placement"] in ("e_eta", "both"):
        QT[3:6, 3:6] = Q
    if p["q_placement"] not in ("e_nu", "e_eta", "both"):
        raise ValueError(f"q_placement must be 'e_nu', 'e_eta' or 'both', not {p['q_placement']!r}")
    return QT


def vessel_P(e_nu, p_gain=390.0):
    """NDO gain function P(X) = 390 L e_nu (4.31)."""
    return p_gain * V_L @ e_nu


def _vessel_signals(t, y, p):
    """Everything the vessel loop computes at (t, y): returns a dict of signals and derivatives."""
    b = p["b_eta"]
    eta, nu, eta_d = y[VESSEL_SLICES["eta"]], y[VESSEL_SLICES["nu"]], y[VESSEL_SLICES["eta_d"]]
    Wc, Wa = y[VESSEL_SLICES["Wc"]], y[VESSEL_SLICES["Wa"]]
    lam = y[VESSEL_SLICES["lam"]].reshape(12, 12)
    yo = y[VESSEL_SLICES["y"]]
    psi = eta[2]
    Rm = vessel_R(psi)
    hd = vessel_hd(eta_d)
    eta_dot = Rm @ nu  # (4.1)
    e_eta = eta - eta_d  # (4.6)
    nu_d = vessel_nu_d(eta, eta_d, b)  # (4.8)
    e_nu = nu - nu_d  # (4.9)
    nu_d_dot = vessel_nu_d_dot(eta, nu, eta_d, b)
    X = np.concatenate([e_nu, e_eta, eta_d])

    # Actor-critic (4.20)-(4.22) with the laws (3.23), (3.24), (3.26).
    Rc = np.asarray(p["R"], dtype=float)
    Rinv = np.linalg.inv(Rc)
    QT = _vessel_QT(p)
    Fx = vessel_F(X, b)
    Gu = vessel_Gu()
    J = vessel_dpsi(X)
    u_r = -0.5 * Rinv @ Gu.T @ J.T @ Wa  # (4.21)
    sigma = J @ (Fx + Gu @ u_r)
    delta_td = Wc @ sigma + X @ QT @ X + u_r @ Rc @ u_r  # (4.22)
    lam_sigma = lam @ sigma
    denom = 1.0 + p["v"] * sigma @ lam_sigma
    dWc = -p["kc"] * lam_sigma * delta_td / denom
    dlam = -p["kc"] * np.outer(lam_sigma, lam_sigma) / denom
    Gbar = J @ Gu @ Rinv @ Gu.T @ J.T
    dWa = -p["ka1"] / np.sqrt(1.0 + sigma @ sigma) * Gbar @ (Wa - Wc) * delta_td - p["ka2"] * (
        Wa - Wc
    )

    # NDO (2.35)/(4.23) with Delta_hat = y + P(X); compensation u = -Delta_hat + u_r (Thm 4.1).
    if p["ndo"]:
        P = vessel_P(e_nu, p["p_gain"])
        dPdX = np.zeros((3, 9))
        dPdX[:, 0:3] = p["p_gain"] * V_L
        delta_hat = yo + P
        u = -delta_hat + u_r
        dy = -dPdX @ (Gu @ u + Gu @ yo + Gu @ P + Fx)
    else:
        delta_hat = np.zeros(3)
        u = u_r
        dy = np.zeros(3)

    tau_ff = V_M @ nu_d_dot + vessel_f(nu_d)  # (4.12)
    tau = u + tau_ff  # (4.11)
    Delta = p["dist_amp"] * np.array(
        [
            4 * np.sin(t + 1.2) + 0.5 * eta_dot[0],
            0.7 * np.sin(t + 0.5) + 0.5 * eta_dot[1],
            0.25 * np.cos(t) + 0.5 * eta_dot[2],
        ]
    )  # (4.27)
    nu_dot = np.linalg.solve(V_M, tau + Delta - vessel_f(nu))  # (4.1)
    return dict(
        eta_dot=eta_dot,
        nu_dot=nu_dot,
        eta_d_dot=hd,
        dWc=dWc,
        dWa=dWa,
        dlam=dlam,
        dy=dy,
        e_eta=e_eta,
        e_nu=e_nu,
        nu_d=nu_d,
        nu_d_dot=nu_d_dot,
        X=X,
        F=Fx,
        u_r=u_r,
        u=u,
        tau=tau,
        tau_ff=tau_ff,
        delta=Delta,
        delta_hat=delta_hat,
        delta_td=delta_td,
    )


def vessel_initial_state(p=None):
    """Initial ODE state (180,) for the vessel loop with parameters ``p`` (defaults if None)."""
    p = dict(VESSEL_DEFAULTS, **(p or {}))
    y0 = np.zeros(VESSEL_NSTATE)
    y0[VESSEL_SLICES["eta"]] = p["eta0"]
    y0[VESSEL_SLICES["nu"]] = p["nu0"]
    y0[VESSEL_SLICES["eta_d"]] = p["eta_d0"]
    y0[VESSEL_SLICES["Wc"]] = p["Wc0"]
    y0[VESSEL_SLICES["Wa"]] = p["Wa0"]
    y0[VESSEL_SLICES["lam"]] = (p["phi0"] * np.eye(12)).ravel()
    if p["ndo"]:
        if p["y0"] is None:
            eta0, nu0, eta_d0 = (y0[VESSEL_SLICES[k]] for k in ("eta", "nu", "eta_d"))
            e_nu0 = nu0 - vessel_nu_d(eta0, eta_d0, p["b_eta"])
            y0[VESSEL_SLICES["y"]] = -vessel_P(e_nu0, p["p_gain"])
        else:
            y0[VESSEL_SLICES["y"]] = p["y0"]
    return y0


def _vessel_parameters(overrides):
    unknown = set(overrides) - set(VESSEL_DEFAULTS)
    if unknown:
        raise TypeError(f"unknown vessel options: {sorted(unknown)}")
    p = dict(VESSEL_DEFAULTS, **overrides)
    _vessel_QT(p)  # validate q_placement early
    return p


def _vessel_rhs(t, y, p):
    sig = _vessel_signals(t, y, p)
    dy = np.empty_like(y)
    dy[VESSEL_SLICES["eta"]] = sig["eta_dot"]
    dy[VESSEL_SLICES["nu"]] = sig["nu_dot"]
    dy[VESSEL_SLICES["eta_d"]] = sig["eta_d_dot"]
    dy[VESSEL_SLICES["Wc"]] = sig["dWc"]
    dy[VESSEL_SLICES["Wa"]] = sig["dWa"]
    dy[VESSEL_SLICES["lam"]] = sig["dlam"].ravel()
    dy[VESSEL_SLICES["y"]] = sig["dy"]
    return dy


def vessel_vector_field(t, y, **overrides):
    """The vessel loop's right-hand side at any ``(t, y)`` (180 entries, ``VESSEL_SLICES``).
    Overrides: ``VESSEL_DEFAULTS``."""
    return _vessel_rhs(float(t), np.asarray(y, dtype=float), _vessel_parameters(overrides))


def vessel_closed_loop(t_eval, **overrides):
    """Simulate the Chapter 4 vessel loop (4.1), (4.8)-(4.23) and return signals at t_eval.

    Covariance resetting: a terminal event fires when the smallest eigenvalue of lam falls to
    phi1; lam is then reset to phi0 I and the integration restarts (times in "reset_times").
    Keyword overrides: see ``VESSEL_DEFAULTS``.  Returns a dict of arrays: t, eta, nu, eta_d,
    Wc, Wa, lam (N,12,12), y, delta_hat, delta (true disturbance), tau, e_eta, e_nu, nu_d,
    u, u_r, delta_td (Bellman error), reset_times, plus ``nfev`` and ``wall_s``.
    """
    p = _vessel_parameters(overrides)
    y0 = vessel_initial_state(p)

    def rhs(t, y):
        return _vessel_rhs(t, y, p)

    events, on_event = None, None
    if p["reset"]:

        def min_eig_event(t, y):
            lam = y[VESSEL_SLICES["lam"]].reshape(12, 12)
            return np.linalg.eigvalsh(0.5 * (lam + lam.T))[0] - p["phi1"]

        min_eig_event.terminal = True
        min_eig_event.direction = -1

        def on_event(t, y):
            y = y.copy()
            y[VESSEL_SLICES["lam"]] = (p["phi0"] * np.eye(12)).ravel()
            return y

        events = min_eig_event

    t_eval = np.asarray(t_eval, dtype=float)
    t_start = time.perf_counter()
    Y, reset_times, nfev = _integrate(
        rhs,
        y0,
        t_eval,
        method=p["method"],
        rtol=p["rtol"],
        atol=p["atol"],
        events=events,
        on_event=on_event,
        solver_options=p["solver_options"],
    )
    wall = time.perf_counter() - t_start

    out = {k: Y[:, sl] for k, sl in VESSEL_SLICES.items() if k != "lam"}
    out["lam"] = Y[:, VESSEL_SLICES["lam"]].reshape(-1, 12, 12)
    sigs = [_vessel_signals(t, y, p) for t, y in zip(t_eval, Y, strict=True)]
    for k in (
        "delta_hat",
        "delta",
        "tau",
        "e_eta",
        "e_nu",
        "nu_d",
        "u",
        "u_r",
        "nu_d_dot",
        "eta_dot",
        "nu_dot",
        "F",
        "delta_td",
    ):
        out[k] = np.array([sg[k] for sg in sigs])
    out["t"] = t_eval.copy()
    out["reset_times"] = reset_times
    out["nfev"] = nfev
    out["wall_s"] = wall
    return out


# ---------------------------------------------------------------------------------------------
# Self-checks
# ---------------------------------------------------------------------------------------------

W_STAR = np.array([2.0, -4.0, 3.0, 2.5, 1.0, 1.0, 1.0, 0.5])  # (3.39)


def _fd_jacobian(fun, X, h=1e-6):
    J = np.zeros((len(fun(X)), len(X)))
    for k in range(len(X)):
        e = np.zeros(len(X))
        e[k] = h
        J[:, k] = (fun(X + e) - fun(X - e)) / (2 * h)
    return J


def _check_hjb_and_jacobians(seed=0):
    rng = np.random.default_rng(seed)
    worst = dict(hjb=0.0, hjb_106=0.0, hjb_half=0.0, arm_jac=0.0, vessel_jac=0.0)
    for _ in range(200):
        X = rng.normal(scale=2.0, size=6)
        worst["hjb"] = max(worst["hjb"], abs(arm_hjb_residual(X, W_STAR, 10.4, 1.0)))
        # Known non-zero residuals of the printed variants (docs/equations.md).
        e12, s = X[1], X[2:4]
        r106 = arm_hjb_residual(X, W_STAR, 10.6, 1.0)
        worst["hjb_106"] = max(worst["hjb_106"], abs(r106 - (0.8 * X[0] * e12 - 1.2 * e12**2)))
        rhalf = arm_hjb_residual(X, W_STAR, 10.4, 0.5)
        worst["hjb_half"] = max(worst["hjb_half"], abs(rhalf - 0.5 * s @ s))
        Jfd = _fd_jacobian(arm_psi, X)
        worst["arm_jac"] = max(worst["arm_jac"], np.max(np.abs(arm_dpsi(X) - Jfd)))
        Xv = rng.normal(size=9)
        Jfd = _fd_jacobian(vessel_psi, Xv)
        worst["vessel_jac"] = max(worst["vessel_jac"], np.max(np.abs(vessel_dpsi(Xv) - Jfd)))
    return worst


def _check_vessel_kinematics(ndo=True, T=5.0, h=1e-4):
    """Finite-difference checks along a trajectory of nu_d' and of e_eta' = R e_nu - b_eta e_eta,
    and of the error-system form e_nu' = F_1(X) + M^-1 (u + Delta)."""
    centres = np.array([0.3, 1.0, 2.0, 3.5, T - 0.5])
    t_eval = np.sort(np.concatenate([centres - h, centres, centres + h]))
    r = vessel_closed_loop(t_eval, ndo=ndo)
    i0 = np.arange(1, len(t_eval), 3)
    b = VESSEL_DEFAULTS["b_eta"]
    fd_nu_d = (r["nu_d"][i0 + 1] - r["nu_d"][i0 - 1]) / (2 * h)
    fd_e_eta = (r["e_eta"][i0 + 1] - r["e_eta"][i0 - 1]) / (2 * h)
    fd_e_nu = (r["e_nu"][i0 + 1] - r["e_nu"][i0 - 1]) / (2 * h)
    res = {}
    res["nu_d_dot_vs_fd"] = np.max(np.abs(r["nu_d_dot"][i0] - fd_nu_d) / (1 + np.abs(fd_nu_d)))
    kin = np.array([vessel_R(r["eta"][i, 2]) @ r["e_nu"][i] - b * r["e_eta"][i] for i in i0])
    res["e_eta_kinematic_vs_fd"] = np.max(np.abs(kin - fd_e_eta) / (1 + np.abs(fd_e_eta)))
    res["e_eta_kinematic_identity"] = np.max(
        np.abs(kin - (r["eta_dot"][i0] - np.array([vessel_hd(e) for e in r["eta_d"][i0]])))
    )
    Minv = np.linalg.inv(V_M)
    e_nu_model = np.array([r["F"][i, 0:3] + Minv @ (r["u"][i] + r["delta"][i]) for i in i0])
    res["e_nu_errsys_vs_plant"] = np.max(np.abs(e_nu_model - (r["nu_dot"][i0] - r["nu_d_dot"][i0])))
    res["e_nu_errsys_vs_fd"] = np.max(np.abs(e_nu_model - fd_e_nu) / (1 + np.abs(fd_e_nu)))
    return res


def _rmse(e):
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1))))


if __name__ == "__main__":
    np.set_printoptions(precision=5, suppress=False, linewidth=120)

    print("== Self checks: HJB residual (3.22) at W of (3.39), basis Jacobians vs FD ==")
    w = _check_hjb_and_jacobians()
    print(f"  max |delta|, a1_22=10.4, actor_factor=1       : {w['hjb']:.3e}")
    print(f"  max |delta - (0.8 e11 e12 - 1.2 e12^2)|, 10.6  : {w['hjb_106']:.3e}")
    print(f"  max |delta - |s|^2/2|, actor_factor=0.5        : {w['hjb_half']:.3e}")
    print(f"  max |arm dpsi - FD|                            : {w['arm_jac']:.3e}")
    print(f"  max |vessel dpsi - FD|                         : {w['vessel_jac']:.3e}")
    assert w["hjb"] < 1e-9, "HJB self-check failed"

    t_arm = np.arange(0, 201) * 0.01  # 0..2 s every 10 ms
    for ctrl in ("rise", "tv_rise"):
        print(f"\n== Arm, controller={ctrl}, 2 s ==")
        r = arm_closed_loop(t_arm, controller=ctrl)
        print(f"  wall {r['wall_s']:.1f} s, nfev {r['nfev']}")
        print(f"  Wc(2)  = {r['Wc'][-1]}")
        print(f"  Wa(2)  = {r['Wa'][-1]}")
        print(
            f"  RMSE e1 over [0,2] s = {_rmse(r['e1']):.6f}; "
            f"|e1(2)| = {np.linalg.norm(r['e1'][-1]):.3e}"
        )
        print(f"  min eig lam(2) = {np.linalg.eigvalsh(r['lam'][-1])[0]:.3e}")

    t_v = np.arange(0, 501) * 0.01  # 0..5 s every 10 ms
    for ndo in (False, True):
        print(f"\n== Vessel, ndo={ndo}, 5 s ==")
        r = vessel_closed_loop(t_v, ndo=ndo)
        print(
            f"  wall {r['wall_s']:.1f} s, nfev {r['nfev']}, resets {len(r['reset_times'])}: "
            f"{np.array2string(r['reset_times'], precision=4)}"
        )
        print(f"  Wc(5)  = {r['Wc'][-1]}")
        print(f"  Wa(5)  = {r['Wa'][-1]}")
        print(f"  RMSE e_eta over [0,5] s = {_rmse(r['e_eta']):.6f}; e_eta(5) = {r['e_eta'][-1]}")
        if ndo:
            err = r["delta"] - r["delta_hat"]
            print(
                f"  |Delta - Delta_hat| at t=0.1,1,5: "
                f"{[float(np.linalg.norm(err[i])) for i in (10, 100, 500)]}"
            )
        print("  checks:", {k: f"{v:.2e}" for k, v in _check_vessel_kinematics(ndo=ndo).items()})
