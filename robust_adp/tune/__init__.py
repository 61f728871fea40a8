"""Tuning numeric leaves of a closed loop by gradient descent through its rollouts (optax)."""

from ._objective import TERMS, TERMS_DOC, MetricObjective, metric_terms
from ._optimise import Iteration, TuneError, TuneParameter, TuneResult, make_optimizer, minimise
from ._run import run_tune
from ._spec import TuneSpec, read_tune_spec
from ._tune import tune

__all__ = [
    "TERMS",
    "TERMS_DOC",
    "Iteration",
    "MetricObjective",
    "TuneError",
    "TuneParameter",
    "TuneResult",
    "TuneSpec",
    "make_optimizer",
    "metric_terms",
    "minimise",
    "read_tune_spec",
    "run_tune",
    "tune",
]
