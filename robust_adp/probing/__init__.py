"""Probing (exploration) signals."""

from ._base import AbstractProbingSignal, NoProbing
from ._sinusoids import SumOfSinusoidsProbing
from ._thesis_arm import ThesisArmProbing

PROBING = {"none": NoProbing, "thesis_arm": ThesisArmProbing, "sinusoids": SumOfSinusoidsProbing}

__all__ = [
    "PROBING",
    "AbstractProbingSignal",
    "NoProbing",
    "SumOfSinusoidsProbing",
    "ThesisArmProbing",
]
