"""Tuning numeric leaves of a closed loop by gradient descent through its rollouts (optax)."""

from ._objective import TERMS as TERMS
from ._objective import TERMS_DOC as TERMS_DOC
from ._objective import MetricObjective as MetricObjective
from ._objective import metric_terms as metric_terms
from ._optimise import Iteration as Iteration
from ._optimise import TuneError as TuneError
from ._optimise import TuneParameter as TuneParameter
from ._optimise import TuneResult as TuneResult
from ._optimise import make_optimizer as make_optimizer
from ._optimise import minimise as minimise
from ._tune import ForwardTerms as ForwardTerms
from ._tune import Rollout as Rollout
from ._tune import tune as tune
