"""Probing (exploration) signals."""

from ._base import AbstractProbingSignal, NoProbing
from ._function import FunctionProbing
from ._sinusoids import SumOfSinusoidsProbing
from ._thesis_arm import ThesisArmProbing

PROBING = {
    "none": NoProbing,
    "thesis_arm": ThesisArmProbing,
    "sinusoids": SumOfSinusoidsProbing,
    "function": FunctionProbing,
}

__all__ = [
    "PROBING",
    "AbstractProbingSignal",
    "FunctionProbing",
    "NoProbing",
    "SumOfSinusoidsProbing",
    "ThesisArmProbing",
]
