"""robust-adp: robust adaptive dynamic programming on JAX.

Components live in the namespaces `plants`, `references`, `disturbances`, `error_systems`,
`controllers`, `learning`, `observers`, `probing`; `ClosedLoop` composes them and `simulate`
integrates the result, or any other `AbstractClosedLoop`, with diffrax.
"""

# First: under `python -m robust_adp` this takes the working directory off the import path
# before any dependency is imported (`_safe_path`).
from . import _safe_path  # noqa: F401, I001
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
from ._axes import Grid, LogUniform, MonteCarlo, Normal, Percent, Uniform, Zip
from ._closed_loop import ClosedLoop, ClosedLoopState, Signals
from ._jax_setup import use_cache
from ._observables import Dimension, Observable
from ._regulator import regulator
from ._simulate import Trajectory, simulate
from .sweep import sweep
from .tune import MetricObjective, TuneParameter, TuneResult, tune

__version__ = "0.1.0"

__all__ = [
    "AbstractClosedLoop",
    "ClosedLoop",
    "ClosedLoopState",
    "Dimension",
    "Grid",
    "LogUniform",
    "MetricObjective",
    "MonteCarlo",
    "Normal",
    "Observable",
    "Percent",
    "Signals",
    "Trajectory",
    "TuneParameter",
    "TuneResult",
    "Uniform",
    "Zip",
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
    "sweep",
    "tune",
    "use_cache",
]
