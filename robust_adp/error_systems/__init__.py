"""Error systems: from plant and reference states to the learner's autonomous model."""

from ._base import AbstractErrorSystem, ErrorSignals
from ._identity import RegulationErrorSystem
from ._kinematic import KinematicErrorSystem
from ._sliding_variable import SlidingVariableErrorSystem

ERROR_SYSTEMS = {
    "sliding_variable": SlidingVariableErrorSystem,
    "kinematic": KinematicErrorSystem,
}

__all__ = [
    "ERROR_SYSTEMS",
    "AbstractErrorSystem",
    "ErrorSignals",
    "KinematicErrorSystem",
    "RegulationErrorSystem",
    "SlidingVariableErrorSystem",
]
