"""Autonomous reference generators."""

from ._base import AbstractReference, ReferenceSignals
from ._function import FunctionReference
from ._linear_exosystem import LinearExosystem

REFERENCES = {"linear_exosystem": LinearExosystem, "function": FunctionReference}

__all__ = [
    "REFERENCES",
    "AbstractReference",
    "FunctionReference",
    "LinearExosystem",
    "ReferenceSignals",
]
