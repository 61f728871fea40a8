"""Online learners: actor-critic with its bases and covariance policies."""

from ._actor_critic import (
    AbstractLearner,
    ActorCritic,
    ActorCriticState,
    LearnerOutput,
    NoLearner,
)
from ._basis import (
    AbstractBasis,
    FunctionBasis,
    PolynomialBasis,
    QuadraticBasis,
    ThesisArmBasis,
    ThesisVesselBasis,
)
from ._covariance import AbstractCovariancePolicy, CovarianceReset, NoCovarianceReset

BASES = {
    "thesis_arm": ThesisArmBasis,
    "thesis_vessel": ThesisVesselBasis,
    "quadratic": QuadraticBasis,
    "polynomial": PolynomialBasis,
    "function": FunctionBasis,
}
COVARIANCE_POLICIES = {"none": NoCovarianceReset, "reset": CovarianceReset}
LEARNERS = {"actor_critic": ActorCritic, "none": NoLearner}

__all__ = [
    "BASES",
    "COVARIANCE_POLICIES",
    "LEARNERS",
    "AbstractBasis",
    "AbstractCovariancePolicy",
    "AbstractLearner",
    "ActorCritic",
    "ActorCriticState",
    "CovarianceReset",
    "FunctionBasis",
    "LearnerOutput",
    "NoCovarianceReset",
    "NoLearner",
    "PolynomialBasis",
    "QuadraticBasis",
    "ThesisArmBasis",
    "ThesisVesselBasis",
]
