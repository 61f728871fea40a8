"""Sweeps: many variants of one closed loop (grids, zips, Monte Carlo), batched and sharded.

`sweep` runs any loop built in Python and returns grid-shaped results; `run_sweep` runs a
spec file (base configs and axes) block by block into one resumable zarr store, `merge`
combines shards' stores and `export` writes the results as netCDF.
"""

from .._axes import Grid, LogUniform, MonteCarlo, Normal, Percent, Uniform, Zip
from ._chunks import export, merge, run_sweep
from ._results import SCALAR_METRICS, STATUS
from ._spec import SpecError, SweepSpec, expand, read_spec, spec_axes
from ._summary import paired_comparison, summarise
from ._sweep import sweep

__all__ = [
    "SCALAR_METRICS",
    "STATUS",
    "Grid",
    "LogUniform",
    "MonteCarlo",
    "Normal",
    "Percent",
    "SpecError",
    "SweepSpec",
    "Uniform",
    "Zip",
    "expand",
    "export",
    "merge",
    "paired_comparison",
    "read_spec",
    "run_sweep",
    "spec_axes",
    "summarise",
    "sweep",
]
