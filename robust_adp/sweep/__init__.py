"""Sweeps: many variants of one closed loop (grids, zips, Monte Carlo), batched and sharded.

`sweep` runs any loop built in Python and returns its outputs per variant as arrays
(`SweepResults`); `robust_adp.app` labels them as a dataset, runs spec files into resumable
stores and distributes blocks over Dask.
"""

from .._axes import MAX_VARIANTS as MAX_VARIANTS
from .._axes import Axis as Axis
from .._axes import Dimension as Dimension
from .._axes import Grid as Grid
from .._axes import LogUniform as LogUniform
from .._axes import MonteCarlo as MonteCarlo
from .._axes import Normal as Normal
from .._axes import Percent as Percent
from .._axes import Uniform as Uniform
from .._axes import Zip as Zip
from .._axes import variant_count as variant_count
from .._axes import variants as variants
from .._variant_checks import invalid_reason as invalid_reason
from ._grid import SweepGrid as SweepGrid
from ._sweep import SCALAR_METRICS as SCALAR_METRICS
from ._sweep import STATUS as STATUS
from ._sweep import WEIGHTS as WEIGHTS
from ._sweep import SweepOptions as SweepOptions
from ._sweep import SweepPlan as SweepPlan
from ._sweep import SweepResults as SweepResults
from ._sweep import collect as collect
from ._sweep import placeholder_results as placeholder_results
from ._sweep import plan_sweep as plan_sweep
from ._sweep import run_block as run_block
from ._sweep import sweep as sweep
