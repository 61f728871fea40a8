"""Plants: the systems being controlled."""

from ._base import AbstractEulerLagrangePlant, AbstractPlant, MechanicalState
from ._control_affine import ControlAffineSystem
from ._euler_lagrange import EulerLagrangeSystem
from ._surface_vessel import SurfaceVessel, VesselState, rotation
from ._two_link_arm import TwoLinkArm

PLANTS = {
    "two_link_arm": TwoLinkArm,
    "surface_vessel": SurfaceVessel,
    "euler_lagrange": EulerLagrangeSystem,
}

__all__ = [
    "PLANTS",
    "AbstractEulerLagrangePlant",
    "AbstractPlant",
    "ControlAffineSystem",
    "EulerLagrangeSystem",
    "MechanicalState",
    "SurfaceVessel",
    "TwoLinkArm",
    "VesselState",
    "rotation",
]
