"""Plants: the systems being controlled."""

from ._base import AbstractEulerLagrangePlant, AbstractPlant, MechanicalState
from ._control_affine import ControlAffineSystem
from ._two_link_arm import TwoLinkArm

PLANTS = {"two_link_arm": TwoLinkArm}

__all__ = [
    "PLANTS",
    "AbstractEulerLagrangePlant",
    "AbstractPlant",
    "ControlAffineSystem",
    "MechanicalState",
    "TwoLinkArm",
]
