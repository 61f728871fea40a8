"""Validated configuration schema (pydantic), one model per TOML table.

Every check here fails before any tracing with a one-line message naming the key.
"""

from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegativeFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Vector = list[FiniteFloat]
Matrix = list[list[FiniteFloat]]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


def square(value: Matrix, name: str = "matrix") -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.ndim != 2 or array.shape[0] != array.shape[1]:
        raise ValueError(f"must be a square matrix, got shape {array.shape}")
    return array


def symmetric_positive_definite(value: Matrix) -> Matrix:
    array = square(value)
    if not np.allclose(array, array.T, rtol=0, atol=1e-12 * max(1.0, np.abs(array).max())):
        raise ValueError("must be symmetric")
    if np.linalg.eigvalsh(array)[0] <= 0:
        raise ValueError(
            f"must be positive definite (smallest eigenvalue {np.linalg.eigvalsh(array)[0]:.3g})"
        )
    return value


def positive_vector(value: Vector) -> Vector:
    if any(v <= 0 for v in value):
        raise ValueError("every entry must be positive")
    return value


def positive_or_vector(value):
    return positive_vector(value) if isinstance(value, list) else value


# --- plants -------------------------------------------------------------------------------


class TwoLinkArmConfig(Strict):
    kind: Literal["two_link_arm"]
    zeta: Annotated[list[FiniteFloat], Field(min_length=5, max_length=5)]
    viscous_friction: Annotated[list[NonNegativeFloat], Field(min_length=2, max_length=2)] = [
        0.0,
        0.0,
    ]

    @field_validator("zeta")
    @classmethod
    def _zeta(cls, value):
        z1, z2, z3 = value[0], value[1], value[2]
        if z3 <= 0 or z1 * z3 - z3**2 - z2**2 <= 0 or z1 <= 2 * abs(z2):
            raise ValueError("gives an inertia matrix that is not positive definite for all q2")
        return value


class SurfaceVesselConfig(Strict):
    kind: Literal["surface_vessel"]
    inertia: Matrix
    damping: Matrix

    @field_validator("inertia")
    @classmethod
    def _inertia(cls, value):
        if np.asarray(value).shape != (3, 3):
            raise ValueError("must be 3x3")
        return symmetric_positive_definite(value)

    @field_validator("damping")
    @classmethod
    def _damping_shape(cls, value):
        if np.asarray(value).shape != (5, 3):
            raise ValueError("must be 5x3 (rows d11, d22, d23, d32, d33)")
        return value


class VesselInitialConfig(Strict):
    eta: Annotated[Vector, Field(min_length=3, max_length=3)]
    nu: Annotated[Vector, Field(min_length=3, max_length=3)]


class MechanicalInitialConfig(Strict):
    q: Vector
    dq: Vector


# --- references, disturbances, probing ----------------------------------------------------


class LinearExosystemConfig(Strict):
    kind: Literal["linear_exosystem"]
    generator: Matrix
    offset: Vector
    initial: Vector

    @model_validator(mode="after")
    def _shapes(self):
        n = len(self.initial)
        if np.asarray(self.generator).shape != (n, n):
            raise ValueError(f"generator must be {n}x{n} to match initial")
        if len(self.offset) != n:
            raise ValueError(f"offset must have length {n} to match initial")
        return self


class SinusoidalDisturbanceConfig(Strict):
    kind: Literal["sinusoidal"]
    amplitude: Vector
    frequency: Vector
    phase: Vector

    @model_validator(mode="after")
    def _shapes(self):
        if not len(self.amplitude) == len(self.frequency) == len(self.phase):
            raise ValueError("amplitude, frequency and phase must have the same length")
        return self


class VesselDisturbanceConfig(Strict):
    kind: Literal["vessel"]
    amplitude: Annotated[Vector, Field(min_length=3, max_length=3)]
    frequency: Annotated[Vector, Field(min_length=3, max_length=3)]
    phase: Annotated[Vector, Field(min_length=3, max_length=3)]
    velocity_gain: FiniteFloat


class ZeroDisturbanceConfig(Strict):
    kind: Literal["zero"]


DisturbanceConfig = Annotated[
    SinusoidalDisturbanceConfig | ZeroDisturbanceConfig, Field(discriminator="kind")
]
VesselDisturbanceChoice = Annotated[
    VesselDisturbanceConfig | ZeroDisturbanceConfig, Field(discriminator="kind")
]


class ThesisArmProbingConfig(Strict):
    kind: Literal["thesis_arm"]
    amplitude: NonNegativeFloat = 75.0
    t_off: NonNegativeFloat = 25.0


class NoProbingConfig(Strict):
    kind: Literal["none"]


ProbingConfig = Annotated[ThesisArmProbingConfig | NoProbingConfig, Field(discriminator="kind")]


# --- error system and robust controllers --------------------------------------------------


class SlidingVariableConfig(Strict):
    kind: Literal["sliding_variable"]
    a1: Matrix

    @field_validator("a1")
    @classmethod
    def _a1(cls, value):
        array = square(value)
        if np.linalg.eigvals(array).real.min() <= 0:
            raise ValueError("must have eigenvalues with positive real part (a1 > 0)")
        return value


class KinematicConfig(Strict):
    kind: Literal["kinematic"]
    b_eta: PositiveFloat


class RISEConfig(Strict):
    kind: Literal["rise"]
    ks: Vector
    alpha: Vector
    beta: PositiveFloat | Vector
    subtract_initial: bool = True
    sign_width: NonNegativeFloat = 0.0

    _positive = field_validator("ks", "alpha")(positive_vector)
    _beta = field_validator("beta")(positive_or_vector)


class TimeVaryingRISEConfig(Strict):
    kind: Literal["tv_rise"]
    ks0: Vector
    gamma1: PositiveFloat
    delta1: PositiveFloat
    alpha0: Vector
    gamma2: PositiveFloat
    delta2: PositiveFloat
    beta: PositiveFloat | Vector
    alpha_argument: Literal["integral", "error"] = "integral"
    subtract_initial: bool = True
    sign_width: NonNegativeFloat = 0.0

    _positive = field_validator("ks0", "alpha0")(positive_vector)
    _beta = field_validator("beta")(positive_or_vector)


class NoControllerConfig(Strict):
    kind: Literal["none"]


ControllerConfig = Annotated[
    RISEConfig | TimeVaryingRISEConfig | NoControllerConfig, Field(discriminator="kind")
]


# --- learner ------------------------------------------------------------------------------


class ActorCriticConfig(Strict):
    kind: Literal["actor_critic"]
    basis: Literal["thesis_arm", "thesis_vessel"]
    Q: Matrix
    Q_on: list[str]
    R: Matrix
    kc: PositiveFloat
    normaliser: PositiveFloat
    ka1: NonNegativeFloat
    ka2: NonNegativeFloat
    actor_factor: PositiveFloat = 1.0
    cost_weight: PositiveFloat = 0.5
    critic_weights0: Vector
    actor_weights0: Vector
    covariance0: Vector | Matrix
    ideal_weights: Vector | None = None
    covariance_policy: Literal["none", "reset"] = "none"
    phi0: PositiveFloat | None = None
    phi1: PositiveFloat | None = None

    _spd = field_validator("Q", "R")(symmetric_positive_definite)

    @field_validator("covariance0")
    @classmethod
    def _covariance0(cls, value):
        if value and isinstance(value[0], list):
            return symmetric_positive_definite(value)
        return positive_vector(value)

    @model_validator(mode="after")
    def _consistent(self):
        n = len(self.critic_weights0)
        if len(self.actor_weights0) != n:
            raise ValueError(f"actor_weights0 must have length {n} like critic_weights0")
        if self.ideal_weights is not None and len(self.ideal_weights) != n:
            raise ValueError(f"ideal_weights must have length {n} like critic_weights0")
        lam = np.asarray(self.covariance0)
        if lam.shape not in ((n,), (n, n)):
            raise ValueError(f"covariance0 must be {n} diagonal entries or a {n}x{n} matrix")
        if self.covariance_policy == "reset":
            if self.phi0 is None or self.phi1 is None:
                raise ValueError("covariance_policy 'reset' needs phi0 and phi1")
            if not self.phi1 < self.phi0:
                raise ValueError("phi1 must be smaller than phi0")
        return self


class NoLearnerConfig(Strict):
    kind: Literal["none"]


LearnerConfig = Annotated[ActorCriticConfig | NoLearnerConfig, Field(discriminator="kind")]


class NoObserverConfig(Strict):
    kind: Literal["none"]


ObserverConfig = Annotated[NoObserverConfig, Field(discriminator="kind")]


class NDOConfig(Strict):
    """`P(X) = scale * L e_nu` (4.31); `Delta_hat(0) = initial_estimate`."""

    kind: Literal["ndo"]
    scale: PositiveFloat
    L: Matrix
    initial_estimate: Annotated[Vector, Field(min_length=3, max_length=3)] = [0.0, 0.0, 0.0]

    @field_validator("L")
    @classmethod
    def _l(cls, value):
        if np.asarray(value).shape != (3, 3):
            raise ValueError("must be 3x3 (P acts on e_nu)")
        return value


VesselObserverConfig = Annotated[NDOConfig | NoObserverConfig, Field(discriminator="kind")]


class MetricsConfig(Strict):
    """Which tracking-error components the RMSE (3.44) sums (default all)."""

    error_components: list[Annotated[int, Field(ge=0)]] | None = None
    settle_fraction: Annotated[float, Field(gt=0, lt=1)] = 0.01


# --- simulation ---------------------------------------------------------------------------


class SimConfig(Strict):
    t0: FiniteFloat = 0.0
    t1: PositiveFloat
    solver: Literal[
        "euler",
        "heun",
        "midpoint",
        "ralston",
        "bosh3",
        "rk4",
        "tsit5",
        "tsit5_unrolled",
        "dopri5",
        "dopri8",
        "kvaerno3",
        "kvaerno5",
    ] = "tsit5"
    adaptive: bool = True
    rtol: PositiveFloat = 1e-7
    atol: PositiveFloat = 1e-7
    dt: PositiveFloat | None = None
    max_steps: Annotated[int, Field(gt=0)] = 2_000_000
    max_events: Annotated[int, Field(gt=0)] = 256
    sample_dt: PositiveFloat = 1e-3
    output_dt: PositiveFloat = 1e-2

    @model_validator(mode="after")
    def _grid(self):
        length = self.t1 - self.t0
        if length <= 0:
            raise ValueError("t1 must be greater than t0")
        for name in ("sample_dt", "output_dt"):
            step = getattr(self, name)
            count = round(length / step)
            if count < 1 or abs(count * step - length) > 1e-9 * max(1.0, abs(self.t1)):
                raise ValueError(f"{name} must divide the run length t1 - t0 = {length:g}")
        if not self.adaptive and self.dt is None:
            raise ValueError("dt is required when adaptive = false")
        return self


class ArmStudyConfig(Strict):
    """A closed loop around an Euler-Lagrange plant (the Chapter 3 study)."""

    study: Literal["arm"]
    description: str = ""
    plant: TwoLinkArmConfig
    model: TwoLinkArmConfig | None = None
    initial: MechanicalInitialConfig
    reference: LinearExosystemConfig
    disturbance: DisturbanceConfig
    error_system: SlidingVariableConfig
    controller: ControllerConfig
    learner: LearnerConfig
    observer: ObserverConfig = NoObserverConfig(kind="none")
    probing: ProbingConfig
    sim: SimConfig
    metrics: MetricsConfig = MetricsConfig()

    @model_validator(mode="after")
    def _dimensions(self):
        n = 2
        checks = {
            "initial.q": len(self.initial.q),
            "initial.dq": len(self.initial.dq),
            "reference.initial": len(self.reference.initial),
            "error_system.a1": len(self.error_system.a1),
        }
        if isinstance(self.disturbance, SinusoidalDisturbanceConfig):
            checks["disturbance.amplitude"] = len(self.disturbance.amplitude)
        if isinstance(self.controller, RISEConfig):
            checks["controller.ks"] = len(self.controller.ks)
            checks["controller.alpha"] = len(self.controller.alpha)
        if isinstance(self.controller, TimeVaryingRISEConfig):
            checks["controller.ks0"] = len(self.controller.ks0)
            checks["controller.alpha0"] = len(self.controller.alpha0)
        if isinstance(self.controller, RISEConfig | TimeVaryingRISEConfig) and isinstance(
            self.controller.beta, list
        ):
            checks["controller.beta"] = len(self.controller.beta)
        if isinstance(self.learner, ActorCriticConfig):
            checks["learner.R"] = len(self.learner.R)
        for key, length in checks.items():
            if length != n:
                raise ValueError(
                    f"{key} must have {n} entries (the arm has {n} joints), got {length}"
                )
        check_learner(self.learner, {"e1": 2, "s": 2, "q_ref": 2}, "thesis_arm", 8)
        if self.metrics.error_components and max(self.metrics.error_components) > 1:
            raise ValueError("metrics.error_components must index e1 (0, 1)")
        return self


def check_learner(learner, blocks: dict, basis: str, size: int) -> None:
    if not isinstance(learner, ActorCriticConfig):
        return
    unknown = [b for b in learner.Q_on if b not in blocks]
    if unknown:
        raise ValueError(f"learner.Q_on: unknown block {unknown[0]!r}; one of {list(blocks)}")
    k = sum(blocks[b] for b in learner.Q_on)
    if np.asarray(learner.Q).shape != (k, k):
        raise ValueError(f"learner.Q must be {k}x{k} for Q_on = {learner.Q_on}")
    if learner.basis != basis:
        raise ValueError(f"learner.basis must be {basis!r} for this study")
    if len(learner.critic_weights0) != size:
        raise ValueError(f"learner.critic_weights0 must have {size} entries for basis {basis!r}")


class VesselStudyConfig(Strict):
    """A surface vessel with kinematic law, feed-forward and an observer (Chapter 4)."""

    study: Literal["vessel"]
    description: str = ""
    plant: SurfaceVesselConfig
    model: SurfaceVesselConfig | None = None
    initial: VesselInitialConfig
    reference: LinearExosystemConfig
    disturbance: VesselDisturbanceChoice
    error_system: KinematicConfig
    controller: NoControllerConfig = NoControllerConfig(kind="none")
    learner: LearnerConfig
    observer: VesselObserverConfig
    probing: NoProbingConfig = NoProbingConfig(kind="none")
    sim: SimConfig
    metrics: MetricsConfig = MetricsConfig()

    @model_validator(mode="after")
    def _dimensions(self):
        if len(self.reference.initial) != 3:
            raise ValueError("reference.initial must have 3 entries (x, y, psi)")
        if isinstance(self.learner, ActorCriticConfig) and len(self.learner.R) != 3:
            raise ValueError("learner.R must be 3x3 (three inputs)")
        check_learner(self.learner, {"e_nu": 3, "e_eta": 3, "eta_d": 3}, "thesis_vessel", 12)
        if self.metrics.error_components and max(self.metrics.error_components) > 2:
            raise ValueError("metrics.error_components must index e_eta (0, 1, 2)")
        return self


StudyConfig = Annotated[ArmStudyConfig | VesselStudyConfig, Field(discriminator="study")]
