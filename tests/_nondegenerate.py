"""Fixtures that break the special cases, shared by the tests of each family.

The shipped configs use one value of many options at which a wrong use gives the same answer:
`G_d = G_u` in every error system, the model equal to the plant, runs from `t = 0`, symmetric
or diagonal matrices, no disturbance on a control-affine plant, a user plant without its own
`C`. The values here are chosen so that each of those slips changes the result:

- `observer_signals`: an observer's model with `G_d` (5 x 3) unlike `G_u` (5 x 2), neither in
  the other's range, and a gain `P(X) = scale L X[1:4]` with `L` neither symmetric nor
  diagonal, on a block that does not start at 0.
- `AFFINE`: a control-affine plant whose `g(x)` is 3 x 2 and depends on `x`, so a disturbance
  that bypassed it would enter with another shape and value.
- `user_arm`: the two-link arm from plain functions, with its own `C(q, q')`, `G(q)` and a
  friction `F(q')` that is neither linear nor odd-symmetric in its argument, evaluated at
  `q != q'` (`STATE`).
- `T0`: a start time other than zero for references and runs.
- `observed_regulator`: a scalar control-affine plant `x' = f(x) + g (u + d)` with a constant
  disturbance and a nonlinear disturbance observer, whose estimation error is
  `d exp(-H (t - t0))`, `H = scale L g` (Theorem 2.2), in closed form.
- `DisturbanceInputPlant` and `DisturbanceInputRegulation`: a linear plant `x' = A x + B u +
  E d` with `E != B` and its regulation error system (`G_d = E`), the loop-level case of an
  observer with `G_d != G_u`.

The plain functions are importable by configs as `tests._nondegenerate:name`. Expected values
in the tests that use them come from closed forms or NumPy, never from the package.
"""

import equinox as eqx
import jax.numpy as jnp
import numpy as np

import robust_adp as radp
from robust_adp import disturbances, error_systems, learning, observers, plants
from robust_adp.error_systems import ErrorSignals

from . import scipy_reference as ref

T0 = 1.25


def asymmetric(rows: int, cols: int | None = None, *, seed: int = 0, shift: float = 0.0):
    """A dense matrix without symmetry or zero entries (plus `shift` on the diagonal)."""
    cols = rows if cols is None else cols
    rng = np.random.default_rng(seed)
    matrix = rng.uniform(0.2, 1.0, (rows, cols)) * rng.choice([-1.0, 1.0], (rows, cols))
    matrix[: min(rows, cols), : min(rows, cols)] += shift * np.eye(min(rows, cols))
    if rows == cols:
        assert np.abs(matrix - matrix.T).max() > 0.1
    return matrix


# --- An observer whose disturbance matrix is not its input matrix ---------------------------

G_U = asymmetric(5, 2, seed=11)
G_D = asymmetric(5, 3, seed=12)
GAIN_MATRIX = asymmetric(3, seed=13, shift=2.0)
GAIN_SCALE = 2.5
GAIN_START = 1
OBSERVER = observers.NonlinearDisturbanceObserver(
    gain=observers.LinearObserverGain(scale=GAIN_SCALE, matrix=GAIN_MATRIX, start=GAIN_START),
    initial_estimate=[0.3, -0.7, 1.1],
)


def gain_jacobian() -> np.ndarray:
    """`dP/dX` of `OBSERVER`: `scale L` on the columns `start:start + 3`, zero elsewhere."""
    jacobian = np.zeros((3, 5))
    jacobian[:, GAIN_START : GAIN_START + 3] = GAIN_SCALE * GAIN_MATRIX
    return jacobian


def observer_signals(seed: int = 0) -> ErrorSignals:
    """An observer's model `X' = F + G_u u + G_d Delta` at a random `X` and `F`."""
    rng = np.random.default_rng(seed)
    return ErrorSignals(
        state=jnp.asarray(rng.normal(size=5)),
        drift=jnp.asarray(rng.normal(size=5)),
        input_matrix=jnp.asarray(G_U),
        disturbance_matrix=jnp.asarray(G_D),
        tracking_error=jnp.zeros(2),
        feedback=jnp.zeros(2),
        feedforward=jnp.zeros(2),
        input_map=jnp.eye(2),
    )


# --- A control-affine plant with its own input matrix and a disturbance ----------------------


def affine_drift(x):
    return jnp.array([x[1] - x[0] ** 3, jnp.sin(x[2]) - 0.5 * x[1], x[0] * x[1] - x[2]])


def affine_input_matrix(x):
    return jnp.array([[1.0 + x[2] ** 2, 0.3], [-0.4, 2.0 + jnp.cos(x[0])], [0.7 * x[1], -1.5]])


AFFINE = plants.ControlAffineSystem(affine_drift, affine_input_matrix, 3)


def affine_numpy(x, u, d):
    """`f(x) + g(x) (u + d)` written out in NumPy."""
    f = np.array([x[1] - x[0] ** 3, np.sin(x[2]) - 0.5 * x[1], x[0] * x[1] - x[2]])
    g = np.array([[1.0 + x[2] ** 2, 0.3], [-0.4, 2.0 + np.cos(x[0])], [0.7 * x[1], -1.5]])
    return f + g @ (np.asarray(u) + np.asarray(d))


# --- A user's Euler-Lagrange plant with its own C, G and F -----------------------------------

ZETA = (5.0, 1.0, 1.0, 1.2, 9.81)
PLANT_ZETA = (5.6, 1.3, 0.8, 1.5, 9.81)
FRICTION = {"b": (0.4, 0.9), "c": (1.5, -0.6)}
STATE = plants.MechanicalState(q=jnp.array([0.7, -1.3]), dq=jnp.array([2.1, 0.4]))


def arm_mass_matrix(q, p):
    """The two-link arm's `M(q)` (3.30) from its lumped `zeta`."""
    z1, z2, z3 = p["zeta"][0], p["zeta"][1], p["zeta"][2]
    c2 = jnp.cos(q[1])
    return jnp.array([[z1 + 2 * z2 * c2, z3 + z2 * c2], [z3 + z2 * c2, z3]])


def arm_coriolis(q, dq, p):
    """The arm's `C(q, q')` (3.31): it reads `sin q2` and both rates."""
    z2 = p["zeta"][1]
    s2 = jnp.sin(q[1])
    return jnp.array([[-z2 * s2 * dq[1], -z2 * s2 * (dq[0] + dq[1])], [z2 * s2 * dq[0], 0.0]])


def arm_gravity(q, p):
    z4, z5 = p["zeta"][3], p["zeta"][4]
    return jnp.array([z4 * jnp.cos(q[0]) + z5 * jnp.cos(q[0] + q[1]), z5 * jnp.cos(q[0] + q[1])])


def offset_friction(dq, p):
    """`F = b q' + c` (viscous plus a constant offset per joint): neither zero nor odd in
    `q'`, so `F(q)` for `F(q')` or a sign slip changes it."""
    return p["b"] * dq + p["c"]


def user_arm(zeta=ZETA, C=arm_coriolis) -> plants.EulerLagrangeSystem:
    """The arm from `arm_mass_matrix`, `C` (default `arm_coriolis`; None: Christoffel's),
    `arm_gravity` and `offset_friction`."""
    return plants.EulerLagrangeSystem(
        dimension=2,
        M=arm_mass_matrix,
        C=C,
        G=arm_gravity,
        F=offset_friction,
        parameters={"zeta": jnp.asarray(zeta), **{k: jnp.asarray(v) for k, v in FRICTION.items()}},
    )


def user_arm_acceleration(q, dq, tau, d, zeta=ZETA) -> np.ndarray:
    """`q'' = M^-1 (tau - C q' - G - F - d)` (3.1) from the independent arm matrices."""
    q, dq = np.asarray(q), np.asarray(dq)
    friction = np.asarray(FRICTION["b"]) * dq + np.asarray(FRICTION["c"])
    forces = tau - ref.arm_C(q, dq, zeta) @ dq - ref.arm_G(q, zeta) - friction - d
    return np.linalg.solve(ref.arm_M(q, zeta), forces)


# --- A scalar loop whose observer's estimation error is a closed form ------------------------

REGULATOR_G = 2.0
REGULATOR_D = 0.5
REGULATOR_L = 1.0
REGULATOR_SCALE = 3.0


def diverging_drift(x):
    """`f(x) = x^2 - x`: from `x0 < 1` the state decays, from `x0 > 1` it escapes to infinity
    at `t = ln(x0 / (x0 - 1))` (with no input)."""
    return x**2 - x


def constant_input_matrix(x):
    return jnp.full((1, 1), REGULATOR_G) + 0.0 * x[0]


def observed_regulator(drift=diverging_drift, x0: float = 0.5) -> radp.ClosedLoop:
    """`x' = f(x) + g (u + d)` with `g = 2`, a constant `d = 0.5` (a sinusoid of frequency 0
    and phase pi/2) and a nonlinear disturbance observer `P = scale L x`, `L = 1`, scale 3, no
    learner. The error system is the regulation one (`G_u = G_d = g`), so `H = dP/dX G_d =
    scale L g = 6` and, for the constant `d` and `Delta_hat(t0) = 0`, the estimation error is
    `d exp(-H (t - t0))` whatever `x` does."""
    loop = radp.regulator(drift, constant_input_matrix, learning.NoLearner(), x0=[x0])
    gain = observers.LinearObserverGain(scale=REGULATOR_SCALE, matrix=[[REGULATOR_L]])
    observer = observers.NonlinearDisturbanceObserver(gain=gain, initial_estimate=[0.0])
    disturbance = disturbances.SinusoidalDisturbance(
        amplitude=[REGULATOR_D], frequency=[0.0], phase=[np.pi / 2]
    )
    return eqx.tree_at(lambda lp: (lp.observer, lp.disturbance), loop, (observer, disturbance))


def regulator_rate(scale: float = REGULATOR_SCALE) -> float:
    """`H = scale L g` of `observed_regulator`."""
    return scale * REGULATOR_L * REGULATOR_G


def first_sample_at_or_below(fraction: float, rate: float, t0: float, dt: float) -> float:
    """The settling time of `exp(-rate (t - t0))` on the samples `t0 + k dt`: the first
    sample at which it is at most `fraction`."""
    k = int(np.ceil(np.log(1 / fraction) / (rate * dt)))
    assert abs(np.log(1 / fraction) / (rate * dt) - k + 0.5) < 0.45, "too close to a sample"
    return t0 + k * dt


# --- A linear plant whose disturbance enters through its own matrix --------------------------

PLANT_A = asymmetric(3, seed=21, shift=-2.0)
PLANT_B = asymmetric(3, 2, seed=22)
PLANT_E = asymmetric(3, 2, seed=23)


class DisturbanceInputPlant(plants.AbstractPlant):
    """`x' = A x + B u + E d`, with `E` unlike `B`."""

    a: jnp.ndarray = eqx.field(converter=jnp.asarray)
    b: jnp.ndarray = eqx.field(converter=jnp.asarray)
    e: jnp.ndarray = eqx.field(converter=jnp.asarray)

    state_type = None

    def vector_field(self, state, control_input, disturbance):
        return self.a @ state + self.b @ control_input + self.e @ disturbance

    def check_state(self, state):
        if jnp.shape(state) != (self.a.shape[0],):
            raise ValueError(f"initial: must have shape ({self.a.shape[0]},)")


class DisturbanceInputRegulation(error_systems.AbstractErrorSystem):
    """Regulation of `DisturbanceInputPlant`: `X = x`, `F = A x`, `G_u = B`, `G_d = E`."""

    tracks = None

    def __call__(self, model, plant_state, reference, reference_state):
        m = model.b.shape[1]
        return ErrorSignals(
            state=plant_state,
            drift=model.a @ plant_state,
            input_matrix=model.b,
            disturbance_matrix=model.e,
            tracking_error=plant_state,
            feedback=jnp.zeros(m),
            feedforward=jnp.zeros(m),
            input_map=jnp.eye(m),
        )

    def lumped_uncertainty(self, plant, plant_state, reference, reference_state, disturbance):
        return disturbance
