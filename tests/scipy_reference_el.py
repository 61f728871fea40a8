"""Independent plain NumPy/SciPy reference of the Chapter 3 loop around an Euler-Lagrange
plant of any dimension `n`.

It generalises the 2-DOF arm of ``scipy_reference`` to a user's plant `M(q) q'' + C(q, q') q'
+ G(q) + F(q') + d = tau` (3.1) given as plain NumPy functions, and like it imports nothing
from ``robust_adp`` and uses no autodiff:

* `C` is built from the Christoffel symbols of the first kind of `M`,
  `C_kj = sum_i 1/2 (dM_kj/dq_i + dM_ki/dq_j - dM_ij/dq_k) q'_i`, with the derivatives of `M`
  by complex step, `dM/dq_i = Im M(q + i h e_i) / h` (no subtraction, so exact to rounding);
  `M` must therefore accept a complex `q` (NumPy's `sin`, `cos`, `cumsum` do).
* The sliding variable (3.3), RISE (2.26) and time-varying RISE (2.29)-(2.31), (3.27)-(3.28),
  the actor-critic laws (3.21)-(3.24), (3.26) and the degree-2 basis with its Jacobian are
  written out by hand.

The integrated state is the physical plant (`q`, `q'`), the reference generator `z`, the RISE
integral `rho`, the running integral of `s` (the argument of time-varying RISE's `alpha`), and
the critic and actor weights and covariance; the error system `X = [e1, s, z]` (3.11) is only
evaluated from it.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np

from .scipy_reference import _integrate

# ---------------------------------------------------------------------------------------------
# Plant and reference
# ---------------------------------------------------------------------------------------------


def christoffel_coriolis(mass_matrix: Callable, q, dq, h: float = 1e-30) -> np.ndarray:
    """`C(q, q')` from the Christoffel symbols of `M`, its derivatives by complex step."""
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


@dataclasses.dataclass(frozen=True)
class Plant:
    """`M(q) q'' + C(q, q') q' + G(q) + F(q') + d = tau` from plain NumPy functions of `q`
    (and `q'` for `F`). `coriolis` None derives `C` from `M` (`christoffel_coriolis`)."""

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


def complex_step_gradient(function: Callable, q, h: float = 1e-30) -> np.ndarray:
    """`d function / dq` of a real-analytic scalar function by complex step."""
    gradient = np.empty(len(q))
    for i in range(len(q)):
        step = np.zeros(len(q), dtype=complex)
        step[i] = 1j * h
        gradient[i] = np.imag(function(q + step)) / h
    return gradient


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
    is the gradient of the potential `V = g sum_k m_k y_k`, by complex step.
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
# Controllers, learner, disturbance, probing
# ---------------------------------------------------------------------------------------------


def _sign(x, width):
    """`sgn(x)`, or `tanh(x / width)` for a positive width."""
    return np.tanh(x / width) if width > 0 else np.sign(x)


@dataclasses.dataclass(frozen=True)
class RISE:
    """(2.26): `eps = (ks + 1)(s - c s(0)) + rho`, `rho' = (ks + 1) alpha s + beta sgn(s)`."""

    ks: np.ndarray
    alpha: np.ndarray
    beta: np.ndarray
    subtract_initial: bool = True
    sign_width: float = 0.0

    def __call__(self, s, s0, rho, sint):
        c = 1.0 if self.subtract_initial else 0.0
        ks, alpha, beta = (np.asarray(x, float) for x in (self.ks, self.alpha, self.beta))
        eps = (ks + 1) * (s - c * s0) + rho
        drho = (ks + 1) * alpha * s + beta * _sign(s, self.sign_width)
        return eps, drho


@dataclasses.dataclass(frozen=True)
class TimeVaryingRISE:
    """(2.29)-(2.31), (3.27)-(3.28), elementwise:
    `eps = (Ks(s) + 1) s - c (Ks(s0) + 1) s0 + rho`,
    `rho' = (ks0 + 1) alpha(a) s + beta sgn(s)`, `a` the integral of `s` or `s` itself, with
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
        c = 1.0 if self.subtract_initial else 0.0
        eps = (self._ks(s) + 1) * s - c * (self._ks(s0) + 1) * s0 + rho
        argument = sint if self.alpha_argument == "integral" else s
        drho = (np.asarray(self.ks0, float) + 1) * self._alpha(argument) * s + np.asarray(
            self.beta, float
        ) * _sign(s, self.sign_width)
        return eps, drho


def quadratic_monomials(x) -> np.ndarray:
    """`[x_1^2, x_1 x_2, ..., x_1 x_m, x_2^2, ..., x_m^2]`: every `x_i x_j`, `i <= j`, row
    by row."""
    m = len(x)
    return np.array([x[i] * x[j] for i in range(m) for j in range(i, m)])


def quadratic_monomials_jacobian(X, m: int) -> np.ndarray:
    """Jacobian of `quadratic_monomials(X[:m])` with respect to all of `X`:
    `d(x_i x_j)/dx_l = [l = i] x_j + [l = j] x_i`."""
    jac = np.zeros((m * (m + 1) // 2, len(X)))
    row = 0
    for i in range(m):
        for j in range(i, m):
            jac[row, i] += X[j]
            jac[row, j] += X[i]
            row += 1
    return jac


@dataclasses.dataclass(frozen=True)
class ActorCritic:
    """(3.21)-(3.24), (3.26) with the basis of every degree-2 monomial of `[e1, s]`, and the
    cost `c (x' Q x + u' R u)` on `x = [e1, s]` (the weighted blocks of `X`):

    `u = -k R^-1 B' dpsi' Wa`, `sigma = dpsi (A + B u)`, `delta = Wc' sigma + c (...)`,
    `Wc' = -kc lam sigma delta / (1 + v sigma' lam sigma)`,
    `lam' = -kc lam sigma sigma' lam / (1 + v sigma' lam sigma)`,
    `Wa' = -ka1 / sqrt(1 + sigma' sigma) dpsi B R^-1 B' dpsi' (Wa - Wc) delta - ka2 (Wa - Wc)`.
    """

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
    covariance0: np.ndarray  # diagonal entries

    def __call__(self, X, A, B, wc, wa, lam, m):
        Q, R = np.asarray(self.Q, float), np.asarray(self.R, float)
        r_inv = np.linalg.inv(R)
        jac = quadratic_monomials_jacobian(X, m)
        u = -self.actor_factor * r_inv @ B.T @ jac.T @ wa
        sigma = jac @ (A + B @ u)
        x = X[:m]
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


@dataclasses.dataclass(frozen=True)
class Loop:
    """The Chapter 3 loop around `plant`: `tau = eps - u + n` (3.29)."""

    plant: Plant
    reference: Reference
    a1: np.ndarray
    controller: RISE | TimeVaryingRISE
    learner: ActorCritic
    disturbance: Sinusoids
    probing: Probing
    q0: np.ndarray
    dq0: np.ndarray

    def slices(self) -> dict[str, slice]:
        """The layout of the integrated state."""
        n, nz = self.plant.dimension, len(self.reference.initial)
        size = (2 * n) * (2 * n + 1) // 2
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
        y0[sl["lam"]] = np.diag(np.asarray(self.learner.covariance0, float)).ravel()
        return y0, self.signals(0.0, y0, np.zeros(self.plant.dimension))["s"]

    def signals(self, t, y, s0) -> dict[str, np.ndarray]:
        """Every signal of the loop at `(t, y)`, and the state's derivatives."""
        sl, n = self.slices(), self.plant.dimension
        q, dq, z = y[sl["q"]], y[sl["dq"]], y[sl["z"]]
        size = sl["Wc"].stop - sl["Wc"].start
        wc, wa, lam = y[sl["Wc"]], y[sl["Wa"]], y[sl["lam"]].reshape(size, size)
        ref, a1 = self.reference, np.asarray(self.a1, float)
        q_ref, dq_ref = ref.position(z), ref.velocity(z)
        e1 = q_ref - q  # (3.3)
        s = (dq_ref - dq) + a1 @ e1  # (3.3)
        X = np.concatenate([e1, s, z])
        # (3.12)-(3.13): A = [-a1 e1 + s; -M^-1 C s; h(z)], B = [0; M^-1; 0].
        mass = self.plant.mass(q)
        mass_inv = np.linalg.inv(mass)
        coriolis = self.plant.coriolis_matrix(q, dq)
        A = np.concatenate([-a1 @ e1 + s, -mass_inv @ (coriolis @ s), ref.field(z)])
        B = np.zeros((len(X), n))
        B[n : 2 * n] = mass_inv
        u, d_wc, d_wa, d_lam, delta = self.learner(X, A, B, wc, wa, lam, 2 * n)
        eps, drho = self.controller(s, s0, y[sl["rho"]], y[sl["sint"]])
        tau = eps - u + self.probing(t)  # (3.29)
        forces = (
            tau
            - coriolis @ dq
            - np.asarray(self.plant.gravity(q), float)
            - np.asarray(self.plant.friction(dq), float)
            - self.disturbance(t)
        )
        return dict(
            e1=e1,
            s=s,
            X=X,
            u=u,
            eps=eps,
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


def simulate(loop: Loop, t_eval, rtol: float = 1e-11, atol: float = 1e-11) -> dict:
    """Integrate `loop` with `solve_ivp(DOP853)`, split at the probing switch-off, and return
    the states at `t_eval` by name (`lam` as `(N, size, size)`), `s0`, `nfev` and `wall_s`."""
    y0, s0 = loop.initial_state()
    t_eval = np.asarray(t_eval, dtype=float)
    start = time.perf_counter()
    Y, _, nfev = _integrate(
        lambda t, y: loop.vector_field(t, y, s0),
        y0,
        t_eval,
        breaks=[loop.probing.t_off],
        method="DOP853",
        rtol=rtol,
        atol=atol,
    )
    out = {name: Y[:, sl] for name, sl in loop.slices().items()}
    size = out["Wc"].shape[1]
    out["lam"] = out["lam"].reshape(-1, size, size)
    out.update(t=t_eval, s0=s0, nfev=nfev, wall_s=time.perf_counter() - start)
    return out
