"""robust-adp: robust adaptive dynamic programming on JAX.

Components live in the namespaces `plants`, `references`, `disturbances`, `error_systems`,
`controllers`, `learning`, `observers`, `probing`; `ClosedLoop` composes them and `simulate`
integrates the result, or any other `AbstractClosedLoop`, with diffrax.
"""

from . import (
    controllers,
    disturbances,
    error_systems,
    learning,
    metrics,
    observers,
    plants,
    probing,
    references,
)
from ._abstract_closed_loop import AbstractClosedLoop, Samples
from ._closed_loop import ClosedLoop, ClosedLoopState, Signals
from ._regulator import regulator
from ._simulate import SolverSettings, Trajectory, simulate

__version__ = "0.1.0"

__all__ = [
    "AbstractClosedLoop",
    "ClosedLoop",
    "ClosedLoopState",
    "Signals",
    "SolverSettings",
    "Trajectory",
    "controllers",
    "disturbances",
    "error_systems",
    "learning",
    "metrics",
    "observers",
    "plants",
    "probing",
    "references",
    "regulator",
    "Samples",
    "simulate",
]
