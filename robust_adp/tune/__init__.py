"""Gain tuning by gradient descent through the closed-loop rollout (optax)."""

from ._objective import TERMS, TERMS_DOC, rollout_terms
from ._optimise import Iteration, Parameter, TuneError, TuneResult, make_optimizer, tune
from ._run import ConfigRollout, run_tune
from ._spec import TuneSpec, read_tune_spec

__all__ = [
    "TERMS",
    "TERMS_DOC",
    "ConfigRollout",
    "Iteration",
    "Parameter",
    "TuneError",
    "TuneResult",
    "TuneSpec",
    "make_optimizer",
    "read_tune_spec",
    "rollout_terms",
    "run_tune",
    "tune",
]
