"""Disturbances acting on the plants."""

from ._base import AbstractDisturbance
from ._sinusoidal import SinusoidalDisturbance, ZeroDisturbance
from ._vessel import VesselDisturbance

DISTURBANCES = {
    "sinusoidal": SinusoidalDisturbance,
    "vessel": VesselDisturbance,
    "zero": ZeroDisturbance,
}

__all__ = [
    "DISTURBANCES",
    "AbstractDisturbance",
    "SinusoidalDisturbance",
    "VesselDisturbance",
    "ZeroDisturbance",
]
