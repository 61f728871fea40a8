"""robust-adp: robust adaptive dynamic programming on JAX.

Components live in the namespaces `plants`, `references`, `disturbances`, `error_systems`,
`controllers`, `learning`, `observers`, `probing`; `ClosedLoop` composes them and `simulate`
integrates the result, or any other `AbstractClosedLoop`, with diffrax (`engine`); `sweep`
and `tune` run many variants of a loop and tune its leaves. This package imports only JAX,
diffrax, equinox, optax, optimistix, lineax, jaxtyping and NumPy. The application (configs,
the command line, run directories, labelled datasets, stores, Dask, figures) is
`robust_adp.app`, imported on its own.
"""

# First: under `python -m robust_adp` this takes the working directory off the import path
# before any dependency is imported (`_safe_path`).
from . import _safe_path  # noqa: F401, I001
from . import controllers as controllers
from . import disturbances as disturbances
from . import engine as engine
from . import error_systems as error_systems
from . import learning as learning
from . import metrics as metrics
from . import observers as observers
from . import plants as plants
from . import probing as probing
from . import references as references
from ._abstract_closed_loop import AbstractClosedLoop as AbstractClosedLoop
from ._abstract_closed_loop import Samples as Samples
from ._axes import Grid as Grid
from ._axes import LogUniform as LogUniform
from ._axes import MonteCarlo as MonteCarlo
from ._axes import Normal as Normal
from ._axes import Percent as Percent
from ._axes import Uniform as Uniform
from ._axes import Zip as Zip
from ._closed_loop import ClosedLoop as ClosedLoop
from ._closed_loop import ClosedLoopState as ClosedLoopState
from ._closed_loop import Signals as Signals
from ._regulator import regulator as regulator
from .engine import MetricSettings as MetricSettings
from .engine import SimulationSettings as SimulationSettings
from .engine import Trajectory as Trajectory
from .engine import simulate as simulate
from .sweep import SweepResults as SweepResults
from .sweep import sweep as sweep
from .tune import MetricObjective as MetricObjective
from .tune import TuneParameter as TuneParameter
from .tune import TuneResult as TuneResult
from .tune import tune as tune

__version__ = "0.1.0"
from ._leaf_path import LeafPath as LeafPath
from ._leaf_path import leaf_path as leaf_path
