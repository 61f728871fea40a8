"""Autonomous reference generators."""

from ._base import AbstractReference, ReferenceSignals
from ._linear_exosystem import LinearExosystem

REFERENCES = {"linear_exosystem": LinearExosystem}

__all__ = ["REFERENCES", "AbstractReference", "LinearExosystem", "ReferenceSignals"]
