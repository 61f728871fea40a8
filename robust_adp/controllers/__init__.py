"""Controllers: robust terms (RISE, time-varying RISE) and classical baselines (PD, PID,
computed torque, LQR)."""

from ._base import (
    AbstractFeedbackController,
    AbstractRobustController,
    ControllerInputs,
    NoRobustControl,
    sign,
)
from ._computed_torque import ComputedTorque
from ._lqr import LQR
from ._pid import PD, PID, PIDState
from ._riccati import solve_continuous_are, solve_lyapunov, stabilising_gain
from ._rise import RISE, RISEState
from ._time_varying_rise import TimeVaryingRISE, TimeVaryingRISEState, saturated_power_gain

CONTROLLERS = {
    "rise": RISE,
    "tv_rise": TimeVaryingRISE,
    "pd": PD,
    "pid": PID,
    "computed_torque": ComputedTorque,
    "lqr": LQR,
    "none": NoRobustControl,
}

__all__ = [
    "CONTROLLERS",
    "LQR",
    "PD",
    "PID",
    "RISE",
    "AbstractFeedbackController",
    "AbstractRobustController",
    "ComputedTorque",
    "ControllerInputs",
    "NoRobustControl",
    "PIDState",
    "RISEState",
    "TimeVaryingRISE",
    "TimeVaryingRISEState",
    "saturated_power_gain",
    "sign",
    "solve_continuous_are",
    "solve_lyapunov",
    "stabilising_gain",
]
