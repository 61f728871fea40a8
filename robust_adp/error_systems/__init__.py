"""Error systems: from plant and reference states to the learner's autonomous model."""

from ._base import AbstractErrorSystem, ErrorSignals
from ._identity import RegulationErrorSystem
from ._sliding_variable import SlidingVariableErrorSystem

ERROR_SYSTEMS = {"sliding_variable": SlidingVariableErrorSystem}

__all__ = [
    "ERROR_SYSTEMS",
    "AbstractErrorSystem",
    "ErrorSignals",
    "RegulationErrorSystem",
    "SlidingVariableErrorSystem",
]
