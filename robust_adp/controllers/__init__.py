"""Robust controllers: RISE and time-varying RISE."""

from ._base import (
    AbstractFeedbackController,
    AbstractRobustController,
    ControllerInputs,
    NoRobustControl,
    sign,
)
from ._rise import RISE, RISEState
from ._time_varying_rise import TimeVaryingRISE, TimeVaryingRISEState, saturated_power_gain

CONTROLLERS = {"rise": RISE, "tv_rise": TimeVaryingRISE, "none": NoRobustControl}

__all__ = [
    "CONTROLLERS",
    "RISE",
    "AbstractFeedbackController",
    "AbstractRobustController",
    "ControllerInputs",
    "NoRobustControl",
    "RISEState",
    "TimeVaryingRISE",
    "TimeVaryingRISEState",
    "saturated_power_gain",
    "sign",
]
