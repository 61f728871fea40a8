"""Disturbances acting on the plants."""

from ._base import AbstractDisturbance
from ._sinusoidal import SinusoidalDisturbance, ZeroDisturbance

DISTURBANCES = {"sinusoidal": SinusoidalDisturbance, "zero": ZeroDisturbance}

__all__ = ["DISTURBANCES", "AbstractDisturbance", "SinusoidalDisturbance", "ZeroDisturbance"]
