"""Independent plain NumPy/SciPy reference implementation of the thesis's closed loops.

This module is a cross-check for the JAX implementation in ``robust_adp``; it deliberately
imports nothing from it and writes every formula out by hand (no autodiff).

Sources: the thesis, chapters 2.2, 3 and 4, with its typos resolved as docs/equations.md's
interpretation choices list them.  Equation numbers below are the thesis's.

* :class:`EulerLagrangeLoop` and :func:`simulate` -- the Chapter 3 loop around any
  Euler-Lagrange plant `M(q) q'' + C(q, q') q' + G(q) + F(q') + d = tau` (3.1) given as plain
  NumPy functions (:class:`Plant`): the sliding variable (3.3), RISE (2.26) or time-varying
  RISE (2.29)-(2.31), (3.27)-(3.28), and the actor-critic (3.21)-(3.26) on a basis with a
  hand-written Jacobian. Where the plant gives no `C`, it comes from the Christoffel symbols
  of `M` by complex step.
* The 2-DOF robot arm of Chapter 3 is one instance of it (:func:`arm_loop`,
  :func:`arm_closed_loop`): its `M`, `C`, `G` (3.30), the basis (3.38), the probing (3.43)
  and the disturbance as plain functions. A pendulum and a planar three-link arm are others.
* :func:`vessel_closed_loop` -- 3-DOF surface vessel, kinematic + feed-forward + actor-critic
  (the same learning laws), optionally with the nonlinear disturbance observer (Ch. 4).

Both integrate the *physical* plant (joint angles / vessel pose and velocities) together with
the controller states; the error systems (3.11) and (4.15) are only evaluated from those states.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable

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
# Chapter 3 around any Euler-Lagrange plant: plant and reference
# ---------------------------------------------------------------------------------------------


def christoffel_coriolis(mass_matrix: Callable, q, dq, h: float = 1e-30) -> np.ndarray:
    """`C(q, q')` from the Christoffel symbols of the first kind of `M`,
    `C_kj = sum_i 1/2 (dM_kj/dq_i + dM_ki/dq_j - dM_ij/dq_k) q'_i`, with the derivatives of
    `M` by complex step, `dM/dq_i = Im M(q + i h e_i) / h` (no subtraction, so exact to
    rounding); `M` must therefore accept a complex `q` (NumPy's `sin`, `cos`, `cumsum` do)."""
    n = len(q)
    dm = np.empty((n, n, n))  # dm[k, j, i] = dM_kj / dq_i
    for i in range(n):
        step = np.zeros(n, dtype=complex)
        step[i] = 1j * h
        dm[:, :, i] = np.imag(np.asarray(mass_matrix(q + step), dtype=complex)) / h
    coriolis = np.zeros((n, n))
    for k in range(n):
        for j in range(n):
            coriolis[k, j] = sum(
                0.5 * (dm[k, j, i] + dm[k, i, j] - dm[i, j, k]) * dq[i] for i in range(n)
            )
    return coriolis


def complex_step_gradient(function: Callable, q, h: float = 1e-30) -> np.ndarray:
    """`d function / dq` of a real-analytic scalar function by complex step."""
    gradient = np.empty(len(q))
    for i in range(len(q)):
        step = np.zeros(len(q), dtype=complex)
        step[i] = 1j * h
        gradient[i] = np.imag(function(q + step)) / h
    return gradient


@dataclasses.dataclass(frozen=True)
class Plant:
    """`M(q) q'' + C(q, q') q' + G(q) + F(q') + d = tau` (3.1) from plain NumPy functions of
    `q` (and `q'` for `F`). `coriolis` None derives `C` from `M` (`christoffel_coriolis`)."""

    dimension: int
    mass_matrix: Callable
    gravity: Callable
    friction: Callable
    coriolis: Callable | None = None

    def coriolis_matrix(self, q, dq):
        if self.coriolis is not None:
            return np.asarray(self.coriolis(q, dq), dtype=float)
        return christoffel_coriolis(self.mass_matrix, q, dq)

    def mass(self, q):
        return np.asarray(self.mass_matrix(q), dtype=float)


@dataclasses.dataclass(frozen=True)
class Reference:
    """An autonomous generator `z' = h(z)` with `q_ref` and its first two time derivatives as
    functions of `z`."""

    initial: np.ndarray
    field: Callable
    position: Callable
    velocity: Callable
    acceleration: Callable


def exosystem(generator, offset, initial) -> Reference:
    """`z' = S z + c`, `q_ref = z`: velocity `S z + c`, acceleration `S (S z + c)`."""
    S, c = np.asarray(generator, float), np.asarray(offset, float)
    return Reference(
        initial=np.asarray(initial, float),
        field=lambda z: S @ z + c,
        position=lambda z: z,
        velocity=lambda z: S @ z + c,
        acceleration=lambda z: S @ (S @ z + c),
    )


def clock(position, velocity, acceleration, t0: float = 0.0) -> Reference:
    """A reference given as a function of time with hand-written derivatives; the generator
    state is the clock, `z = [t]`, `z' = 1`."""
    return Reference(
        initial=np.array([t0]),
        field=lambda z: np.ones(1),
        position=lambda z: np.asarray(position(z[0]), float),
        velocity=lambda z: np.asarray(velocity(z[0]), float),
        acceleration=lambda z: np.asarray(acceleration(z[0]), float),
    )


# ---------------------------------------------------------------------------------------------
# Controllers, learner, disturbance, probing
# ---------------------------------------------------------------------------------------------


def _sign(x, width):
    """`sgn(x)`, or `tanh(x / width)` for a positive width."""
    return np.tanh(x / width) if width > 0 else np.sign(x)


@dataclasses.dataclass(frozen=True)
class RISE:
    """(2.26): `eps = (ks + 1)(s - c s(0)) + rho`, `rho' = (ks + 1) alpha s + beta sgn(s)`,
    `c = 1` where the initial sliding variable is subtracted, else 0."""

    ks: np.ndarray
    alpha: np.ndarray
    beta: np.ndarray
    subtract_initial: bool = True
    sign_width: float = 0.0

    def __call__(self, s, s0, rho, sint):
        """The estimate `eps` of `f + d` and `rho'` (`sint`, the integral of `s`, unused)."""
        c = 1.0 if self.subtract_initial else 0.0
        ks, alpha, beta = (np.asarray(x, float) for x in (self.ks, self.alpha, self.beta))
        eps = (ks + 1) * (s - c * s0) + rho
        drho = (ks + 1) * alpha * s + beta * _sign(s, self.sign_width)
        return eps, drho


@dataclasses.dataclass(frozen=True)
class TimeVaryingRISE:
    """(2.29)-(2.31), (3.27)-(3.28), elementwise:
    `eps = (Ks(s) + 1) s - c (Ks(s0) + 1) s0 + rho`,
    `rho' = (ks0 + 1) alpha(a) s + beta sgn(s)`, `a` the integral of `s` (`"integral"`) or
    `s` itself (`"s"`), with
    `Ks(x) = ks0 |x|^(gamma1 - 1)` for `|x| > delta1`, else `ks0 delta1^(gamma1 - 1)`, and
    `alpha(x) = alpha0 |x|^(gamma2 - 1)` for `|x| > delta2`, else `alpha0 delta2^(gamma2 - 1)`.
    """

    ks0: np.ndarray
    gamma1: float
    delta1: float
    alpha0: np.ndarray
    gamma2: float
    delta2: float
    beta: np.ndarray
    alpha_argument: str = "integral"
    subtract_initial: bool = True
    sign_width: float = 0.0

    def __post_init__(self):
        if self.alpha_argument not in ("integral", "s"):
            raise ValueError(
                f"alpha_argument must be 'integral' or 's', not {self.alpha_argument!r}"
            )

    def _ks(self, x):
        x = np.abs(x)
        low = np.asarray(self.ks0, float) * self.delta1 ** (self.gamma1 - 1)
        with np.errstate(divide="ignore"):
            high = np.asarray(self.ks0, float) * x ** (self.gamma1 - 1)
        return np.where(x > self.delta1, high, low)

    def _alpha(self, x):
        x = np.abs(x)
        low = np.asarray(self.alpha0, float) * self.delta2 ** (self.gamma2 - 1)
        high = np.asarray(self.alpha0, float) * x ** (self.gamma2 - 1)
        return np.where(x > self.delta2, high, low)

    def __call__(self, s, s0, rho, sint):
        """The estimate `eps` of `f + d` and `rho'`, from `s`, `s(0)`, `rho` and the integral
        `sint` of `s`."""
        c = 1.0 if self.subtract_initial else 0.0
        eps = (self._ks(s) + 1) * s - c * (self._ks(s0) + 1) * s0 + rho
        argument = sint if self.alpha_argument == "integral" else s
        drho = (np.asarray(self.ks0, float) + 1) * self._alpha(argument) * s + np.asarray(
            self.beta, float
        ) * _sign(s, self.sign_width)
        return eps, drho


@dataclasses.dataclass(frozen=True)
class Basis:
    """A critic and actor basis `psi(X)` of `size` functions with its hand-written Jacobian
    `dpsi/dX` (`size x len(X)`)."""

    size: int
    values: Callable
    jacobian: Callable


def quadratic_monomials(X, m: int) -> np.ndarray:
    """`[x_1^2, x_1 x_2, ..., x_1 x_m, x_2^2, ..., x_m^2]` of `x = X[:m]`: every `x_i x_j`,
    `i <= j`, row by row."""
    return np.array([X[i] * X[j] for i in range(m) for j in range(i, m)])


def quadratic_monomials_jacobian(X, m: int) -> np.ndarray:
    """Jacobian of `quadratic_monomials(X, m)` with respect to all of `X`:
    `d(x_i x_j)/dx_l = [l = i] x_j + [l = j] x_i`."""
    jac = np.zeros((m * (m + 1) // 2, len(X)))
    row = 0
    for i in range(m):
        for j in range(i, m):
            jac[row, i] += X[j]
            jac[row, j] += X[i]
            row += 1
    return jac


def quadratic_basis(m: int) -> Basis:
    """Every degree-2 monomial of the first `m` entries of `X` (`quadratic_monomials`)."""
    return Basis(
        size=m * (m + 1) // 2,
        values=functools.partial(quadratic_monomials, m=m),
        jacobian=functools.partial(quadratic_monomials_jacobian, m=m),
    )


@dataclasses.dataclass(frozen=True)
class ActorCritic:
    """(3.21)-(3.24), (3.26) on `basis`, with the cost `c (x' Q x + u' R u)` on the first
    `len(Q)` entries `x` of `X`:

    `u = -k R^-1 B' dpsi' Wa` (3.21, `k` the actor factor), `sigma = dpsi (A + B u)`,
    `delta = Wc' sigma + c (x' Q x + u' R u)` (3.22),
    `Wc' = -kc lam sigma delta / (1 + v sigma' lam sigma)` (3.23),
    `lam' = -kc lam sigma sigma' lam / (1 + v sigma' lam sigma)` (3.24, typo fixed),
    `Wa' = -ka1 / sqrt(1 + sigma' sigma) dpsi B R^-1 B' dpsi' (Wa - Wc) delta - ka2 (Wa - Wc)`
    (3.26). `covariance0` is `lam(0)`, or its diagonal.
    """

    basis: Basis
    Q: np.ndarray
    R: np.ndarray
    kc: float
    normaliser: float
    ka1: float
    ka2: float
    actor_factor: float
    cost_weight: float
    critic_weights0: np.ndarray
    actor_weights0: np.ndarray
    covariance0: np.ndarray

    def initial_covariance(self) -> np.ndarray:
        covariance = np.asarray(self.covariance0, dtype=float)
        return np.diag(covariance) if covariance.ndim == 1 else covariance

    def __call__(self, X, A, B, wc, wa, lam):
        """`u`, `Wc'`, `Wa'`, `lam'` and the Bellman error `delta` for the model
        `X' = A + B u` at `X` (`lam` symmetric)."""
        Q, R = np.asarray(self.Q, float), np.asarray(self.R, float)
        r_inv = np.linalg.inv(R)
        jac = self.basis.jacobian(X)
        u = -self.actor_factor * r_inv @ B.T @ jac.T @ wa
        sigma = jac @ (A + B @ u)
        x = X[: len(Q)]
        delta = wc @ sigma + self.cost_weight * (x @ Q @ x + u @ R @ u)
        lam_sigma = lam @ sigma
        gain = self.kc / (1.0 + self.normaliser * sigma @ lam_sigma)
        d_wc = -gain * lam_sigma * delta
        d_lam = -gain * np.outer(lam_sigma, lam_sigma)
        jac_b = jac @ B
        d_wa = -self.ka1 / np.sqrt(1.0 + sigma @ sigma) * (
            jac_b @ r_inv @ jac_b.T @ (wa - wc)
        ) * delta - self.ka2 * (wa - wc)
        return u, d_wc, d_wa, d_lam, delta


@dataclasses.dataclass(frozen=True)
class Sinusoids:
    """`d_i(t) = amplitude_i sin(frequency_i t + phase_i)`."""

    amplitude: np.ndarray
    frequency: np.ndarray
    phase: np.ndarray

    def __call__(self, t):
        return np.asarray(self.amplitude) * np.sin(np.asarray(self.frequency) * t + self.phase)


@dataclasses.dataclass(frozen=True)
class Probing:
    """`n_i(t) = sum_k amplitude_ik sin(frequency_ik t)` for `t < t_off`, zero afterwards."""

    amplitude: np.ndarray
    frequency: np.ndarray
    t_off: float

    def __call__(self, t):
        if t >= self.t_off:
            return np.zeros(np.shape(self.amplitude)[0])
        return np.sum(np.asarray(self.amplitude) * np.sin(np.asarray(self.frequency) * t), axis=1)


# ---------------------------------------------------------------------------------------------
# The closed loop
# ---------------------------------------------------------------------------------------------

SIGNALS = ("tau", "e1", "s", "u", "eps", "n", "delta")  # what `simulate` returns beside the states


@dataclasses.dataclass(frozen=True)
class EulerLagrangeLoop:
    """The Chapter 3 loop around `plant`: `tau = eps - u + n` (3.29).

    `disturbance` is a function of time, `d(t)`; `probing` one with a switch-off time `t_off`
    (the integration is split there)."""

    plant: Plant
    reference: Reference
    a1: np.ndarray
    controller: RISE | TimeVaryingRISE
    learner: ActorCritic
    disturbance: Callable
    probing: Callable
    q0: np.ndarray
    dq0: np.ndarray

    def slices(self) -> dict[str, slice]:
        """The layout of the integrated state: `q`, `q'`, the reference generator's state `z`,
        the RISE integral `rho`, the integral `sint` of `s`, `Wc`, `Wa` and `lam` (row by
        row)."""
        n, nz = self.plant.dimension, len(self.reference.initial)
        size = self.learner.basis.size
        sizes = dict(q=n, dq=n, z=nz, rho=n, sint=n, Wc=size, Wa=size, lam=size * size)
        out, start = {}, 0
        for name, count in sizes.items():
            out[name] = slice(start, start + count)
            start += count
        return out

    def initial_state(self) -> tuple[np.ndarray, np.ndarray]:
        """The integrated state at t = 0 and the initial sliding variable `s(0)`."""
        sl = self.slices()
        y0 = np.zeros(sl["lam"].stop)
        y0[sl["q"]], y0[sl["dq"]], y0[sl["z"]] = self.q0, self.dq0, self.reference.initial
        y0[sl["Wc"]] = self.learner.critic_weights0
        y0[sl["Wa"]] = self.learner.actor_weights0
        y0[sl["lam"]] = self.learner.initial_covariance().ravel()
        return y0, self.signals(0.0, y0, np.zeros(self.plant.dimension))["s"]

    def _error_dynamics(self, q, dq, e1, s, z):
        """(3.12)-(3.13): `A = [-a1 e1 + s; -M^-1 C s; h(z)]`, `B = [0; M^-1; 0]`, with
        `M(q)` and `C(q, q')`."""
        n, a1 = self.plant.dimension, np.asarray(self.a1, float)
        mass = self.plant.mass(q)
        mass_inv = np.linalg.inv(mass)
        coriolis = self.plant.coriolis_matrix(q, dq)
        A = np.concatenate([-a1 @ e1 + s, -mass_inv @ (coriolis @ s), self.reference.field(z)])
        B = np.zeros((len(A), n))
        B[n : 2 * n] = mass_inv
        return A, B, mass, coriolis

    def learning_laws(self, X, wc, wa, lam):
        """The learner at the augmented state `X = [e1, s, z]` alone (3.11), with
        `q = q_ref - e1` and `q' = q_ref' + a1 e1 - s`: `u`, `Wc'`, `Wa'`, `lam'`, `delta`."""
        n, a1 = self.plant.dimension, np.asarray(self.a1, float)
        X = np.asarray(X, dtype=float)
        e1, s, z = X[:n], X[n : 2 * n], X[2 * n :]
        q = self.reference.position(z) - e1
        dq = self.reference.velocity(z) + a1 @ e1 - s
        A, B, _, _ = self._error_dynamics(q, dq, e1, s, z)
        return self.learner(X, A, B, wc, wa, lam)

    def signals(self, t, y, s0) -> dict[str, np.ndarray]:
        """Every signal of the loop at `(t, y)`, and the state's derivatives, for the initial
        sliding variable `s0` that the RISE estimate subtracts."""
        sl = self.slices()
        q, dq, z = y[sl["q"]], y[sl["dq"]], y[sl["z"]]
        size = self.learner.basis.size
        wc, wa, lam = y[sl["Wc"]], y[sl["Wa"]], y[sl["lam"]].reshape(size, size)
        ref, a1 = self.reference, np.asarray(self.a1, float)
        e1 = ref.position(z) - q  # (3.3)
        s = (ref.velocity(z) - dq) + a1 @ e1  # (3.3)
        X = np.concatenate([e1, s, z])
        A, B, mass, coriolis = self._error_dynamics(q, dq, e1, s, z)
        u, d_wc, d_wa, d_lam, delta = self.learner(X, A, B, wc, wa, lam)
        eps, drho = self.controller(s, s0, y[sl["rho"]], y[sl["sint"]])
        n = np.asarray(self.probing(t), dtype=float)
        tau = eps - u + n  # (3.29)
        # Plant (3.1): M q'' = tau - C q' - G - F - d
        forces = (
            tau
            - coriolis @ dq
            - np.asarray(self.plant.gravity(q), float)
            - np.asarray(self.plant.friction(dq), float)
            - np.asarray(self.disturbance(t), float)
        )
        return dict(
            e1=e1,
            s=s,
            X=X,
            u=u,
            eps=eps,
            n=n,
            tau=tau,
            delta=delta,
            ddq=np.linalg.solve(mass, forces),
            dz=ref.field(z),
            drho=drho,
            dWc=d_wc,
            dWa=d_wa,
            dlam=d_lam,
        )

    def vector_field(self, t, y, s0) -> np.ndarray:
        sl, sig = self.slices(), self.signals(t, y, s0)
        dy = np.empty_like(y)
        dy[sl["q"]] = y[sl["dq"]]
        dy[sl["dq"]] = sig["ddq"]
        dy[sl["z"]] = sig["dz"]
        dy[sl["rho"]] = sig["drho"]
        dy[sl["sint"]] = sig["s"]
        dy[sl["Wc"]] = sig["dWc"]
        dy[sl["Wa"]] = sig["dWa"]
        dy[sl["lam"]] = sig["dlam"].ravel()
        return dy


def simulate(
    loop: EulerLagrangeLoop,
    t_eval,
    rtol: float = 1e-11,
    atol: float = 1e-11,
    method: str = "DOP853",
    solver_options=None,
) -> dict:
    """Integrate `loop` with `solve_ivp`, split at the probing switch-off, and return the
    states at `t_eval` by name (`lam` as `(N, size, size)`), the signals `SIGNALS` there
    (`delta` the Bellman error, `n` the probing), `t`, `s0`, `nfev` and `wall_s` (the
    integration's)."""
    y0, s0 = loop.initial_state()
    t_eval = np.asarray(t_eval, dtype=float)
    start = time.perf_counter()
    Y, _, nfev = _integrate(
        lambda t, y: loop.vector_field(t, y, s0),
        y0,
        t_eval,
        breaks=[loop.probing.t_off],
        method=method,
        rtol=rtol,
        atol=atol,
        solver_options=solver_options,
    )
    wall = time.perf_counter() - start
    out = {name: Y[:, sl] for name, sl in loop.slices().items()}
    size = loop.learner.basis.size
    out["lam"] = out["lam"].reshape(-1, size, size)
    sigs = [loop.signals(t, y, s0) for t, y in zip(t_eval, Y, strict=True)]
    for key in SIGNALS:
        out[key] = np.array([sg[key] for sg in sigs])
    out.update(t=t_eval.copy(), s0=s0, nfev=nfev, wall_s=wall)
    return out


# ---------------------------------------------------------------------------------------------
# Instances: a pendulum and a planar three-link arm
# ---------------------------------------------------------------------------------------------


def pendulum(m: float, length: float, g: float, b: float) -> Plant:
    """A point mass `m` on a massless rod of length `l`, viscous friction `b`: `M = m l^2`,
    `G = m g l sin q`, `F = b q'` (`C = 0`: `M` is constant)."""
    return Plant(
        dimension=1,
        mass_matrix=lambda q: np.full((1, 1), m * length**2),
        gravity=lambda q: m * g * length * np.sin(q),
        friction=lambda dq: b * dq,
    )


def three_link_arm(m, length, g: float, b, link_inertia: float = 1e-2) -> Plant:
    """A planar arm of point masses `m_k` at the ends of links of lengths `l_k`, each joint
    with inertia `link_inertia` and viscous friction `b`, under gravity `g` along `-y`.

    With `a_i = q_1 + ... + q_i` the absolute link angles, mass `k` sits at
    `sum_{i <= k} l_i (cos a_i, sin a_i)`; its kinetic energy gives
    `M_ij = link_inertia [i = j] + sum_{k >= max(i, j)} m_k sum_{r = i..k} sum_{c = j..k}
    l_r l_c cos(a_r - a_c)` (from `J_k' J_k`, `J_k` the Jacobian of mass `k`'s position). `G`
    is the gradient of the potential `V = g sum_k m_k y_k`, by complex step; `C` comes from
    the Christoffel symbols of `M`.
    """
    m, length, b = (np.asarray(x, dtype=float) for x in (m, length, b))

    def mass_matrix(q):
        angles = np.cumsum(q)
        mass = link_inertia * np.eye(3, dtype=angles.dtype)
        for i in range(3):
            for j in range(3):
                for k in range(max(i, j), 3):
                    mass[i, j] += m[k] * sum(
                        length[r] * length[c] * np.cos(angles[r] - angles[c])
                        for r in range(i, k + 1)
                        for c in range(j, k + 1)
                    )
        return mass

    def potential(q):
        heights = np.cumsum(length * np.sin(np.cumsum(q)))
        return g * np.sum(m * heights)

    return Plant(
        dimension=3,
        mass_matrix=mass_matrix,
        gravity=lambda q: complex_step_gradient(potential, q),
        friction=lambda dq: b * dq,
    )


# ---------------------------------------------------------------------------------------------
# Chapter 3: the 2-DOF robot arm, an instance of the loop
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


def arm_no_friction(dq):
    """F(q') = 0: the thesis gives the arm no friction model."""
    return np.zeros(2)


def arm_disturbance(t, amplitude=50.0):
    """The disturbance d(t) = amplitude [sin t, cos t] of the arm's runs."""
    return amplitude * np.array([np.sin(t), np.cos(t)])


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


@dataclasses.dataclass(frozen=True)
class ThesisArmProbing:
    """(3.43) for `t < t_off`, zero afterwards (`t_off = 0`: no probing)."""

    amplitude: float
    t_off: float

    def __call__(self, t):
        return arm_probing(t, self.amplitude) if t < self.t_off else np.zeros(2)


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


ARM_BASIS = Basis(size=8, values=arm_psi, jacobian=arm_dpsi)


def _arm_a1(p):
    if p["a1"] is not None:
        return np.asarray(p["a1"], dtype=float)
    return np.array([[15.6, 10.6], [10.6, float(p["a1_22"])]])


def _arm_parameters(overrides):
    unknown = set(overrides) - set(ARM_DEFAULTS)
    if unknown:
        raise TypeError(f"unknown arm options: {sorted(unknown)}")
    p = dict(ARM_DEFAULTS, **overrides)
    p["zeta"] = tuple(float(z) for z in p["zeta"])
    return p


def _arm_controller(p) -> RISE | TimeVaryingRISE:
    if p["controller"] == "rise":
        return RISE(
            ks=p["ks"], alpha=p["alpha"], beta=p["beta"], subtract_initial=p["subtract_initial"]
        )
    if p["controller"] == "tv_rise":
        return TimeVaryingRISE(
            ks0=p["ks0"],
            gamma1=p["g1"],
            delta1=p["d1"],
            alpha0=p["a0"],
            gamma2=p["g2"],
            delta2=p["d2"],
            beta=p["beta"],
            alpha_argument=p["alpha_argument"],
            subtract_initial=p["subtract_initial"],
        )
    raise ValueError(f"controller must be 'rise' or 'tv_rise', not {p['controller']!r}")


def arm_loop(**overrides) -> EulerLagrangeLoop:
    """The Chapter 3 arm loop (3.1), (3.3), (3.21)-(3.29) as an `EulerLagrangeLoop`: the plant
    `arm_M`, `arm_C`, `arm_G` at `zeta` (and `friction`), the reference `q_ref' = S q_ref`,
    the basis (3.38) with the cost `1/2 (x' Q x + u' R u)` on `x = [e1, s]`, the disturbance
    `d_amp [sin t, cos t]` and the probing (3.43). Keyword overrides: see ``ARM_DEFAULTS``."""
    p = _arm_parameters(overrides)
    zeta = p["zeta"]
    plant = Plant(
        dimension=2,
        mass_matrix=functools.partial(arm_M, zeta=zeta),
        gravity=functools.partial(arm_G, zeta=zeta),
        friction=arm_no_friction if p["friction"] is None else p["friction"],
        coriolis=functools.partial(arm_C, zeta=zeta),
    )
    learner = ActorCritic(
        basis=ARM_BASIS,
        Q=p["Q"],
        R=p["R"],
        kc=p["kc"],
        normaliser=p["v"],
        ka1=p["ka1"],
        ka2=p["ka2"],
        actor_factor=p["actor_factor"],
        cost_weight=0.5,  # 1/2 X' Q_T X + 1/2 u' R u (3.22), Q_T = diag(Q, 0)
        critic_weights0=p["Wc0"],
        actor_weights0=p["Wa0"],
        covariance0=p["lam0"],
    )
    return EulerLagrangeLoop(
        plant=plant,
        reference=exosystem(S_REF, np.zeros(2), p["q_ref0"]),
        a1=_arm_a1(p),
        controller=_arm_controller(p),
        learner=learner,
        disturbance=functools.partial(arm_disturbance, amplitude=p["d_amp"]),
        probing=ThesisArmProbing(p["probe_amp"], p["t_probe_off"] if p["probing"] else 0.0),
        q0=np.asarray(p["q0"], dtype=float),
        dq0=np.asarray(p["dq0"], dtype=float),
    )


# State layout of the arm ODE (90 entries); `z` is q_ref.
ARM_SLICES = arm_loop().slices()
ARM_NSTATE = ARM_SLICES["lam"].stop


def arm_initial_state(p=None):
    """Initial ODE state (90,) and s(0) of the arm loop with parameters ``p`` (None: defaults)."""
    return arm_loop(**(p or {})).initial_state()


def arm_vector_field(t, y, s0, **overrides):
    """The arm loop's right-hand side at any ``(t, y)`` (90 entries, ``ARM_SLICES``), for the
    initial sliding variable ``s0`` that the RISE estimate subtracts. Overrides: ``ARM_DEFAULTS``.
    """
    loop = arm_loop(**overrides)
    return loop.vector_field(float(t), np.asarray(y, dtype=float), np.asarray(s0, float))


def arm_closed_loop(t_eval, **overrides):
    """Simulate the Chapter 3 arm loop (3.1), (3.3), (3.21)-(3.29) and return signals at t_eval.

    Keyword overrides: see ``ARM_DEFAULTS``.  Returns `simulate`'s dict: t, q, dq, z (q_ref),
    rho, sint (integral of s), Wc, Wa, lam (N,8,8), tau, e1, s, u, eps, n, delta (Bellman
    error), s0, plus ``nfev`` and ``wall_s``.
    """
    p = _arm_parameters(overrides)
    return simulate(
        arm_loop(**overrides),
        t_eval,
        rtol=p["rtol"],
        atol=p["atol"],
        method=p["method"],
        solver_options=p["solver_options"],
    )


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
    a1 = np.asarray(ARM_DEFAULTS["a1_22"] if a1 is None else a1, dtype=float)
    gain = dict(a1_22=float(a1)) if a1.ndim == 0 else dict(a1=a1)
    loop = arm_loop(actor_factor=actor_factor, zeta=zeta, Q=Q, R=R, **gain)
    W = np.asarray(W, dtype=float)
    return loop.learning_laws(X, W, W, np.eye(8))[4]


def _arm_signals(t, y, s0, a1, p):
    """The arm loop's signals by the names the benchmark scripts read (`dqr` is `dz`)."""
    sig = arm_loop(**dict(p, a1=a1)).signals(t, y, s0)
    return dict(sig, dqr=sig["dz"])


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


VESSEL_BASIS = Basis(size=12, values=vessel_psi, jacobian=vessel_dpsi)


def _vessel_learner(p) -> ActorCritic:
    """(4.20)-(4.22): `u_r = -1/2 R^-1 G_u' dpsi' Wa` (4.21), `delta = Wc' sigma + X' Q_T X +
    u_r' R u_r` (4.22), and the laws (3.23), (3.24), (3.26)."""
    return ActorCritic(
        basis=VESSEL_BASIS,
        Q=_vessel_QT(p),
        R=p["R"],
        kc=p["kc"],
        normaliser=p["v"],
        ka1=p["ka1"],
        ka2=p["ka2"],
        actor_factor=0.5,
        cost_weight=1.0,
        critic_weights0=p["Wc0"],
        actor_weights0=p["Wa0"],
        covariance0=p["phi0"] * np.ones(12),
    )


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
    Fx = vessel_F(X, b)
    Gu = vessel_Gu()
    u_r, dWc, dWa, dlam, delta_td = _vessel_learner(p)(X, Fx, Gu, Wc, Wa, lam)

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
