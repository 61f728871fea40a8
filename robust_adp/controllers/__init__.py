"""Robust controllers: RISE and time-varying RISE."""

from ._base import AbstractRobustController, NoRobustControl, sign
from ._rise import RISE, RISEState
from ._time_varying_rise import TimeVaryingRISE, TimeVaryingRISEState, saturated_power_gain

CONTROLLERS = {"rise": RISE, "tv_rise": TimeVaryingRISE, "none": NoRobustControl}

__all__ = [
    "CONTROLLERS",
    "RISE",
    "AbstractRobustController",
    "NoRobustControl",
    "RISEState",
    "TimeVaryingRISE",
    "TimeVaryingRISEState",
    "saturated_power_gain",
    "sign",
]
