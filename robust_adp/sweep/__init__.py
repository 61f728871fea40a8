"""Sweeps: many variants of one closed loop (grids, zips, Monte Carlo), batched and sharded.

`sweep` runs any loop built in Python; `run_sweep` runs a spec file (base configs and axes)
in resumable chunk files, `merge` combines shards.
"""

from .._axes import Grid, MonteCarlo, Normal, Percent, Uniform, Zip
from ._chunks import merge, paired_comparison, run_sweep, summarise
from ._spec import SpecError, SweepSpec, expand, read_spec, spec_axes
from ._sweep import SCALAR_METRICS, STATUS, sweep

__all__ = [
    "SCALAR_METRICS",
    "STATUS",
    "Grid",
    "MonteCarlo",
    "Normal",
    "Percent",
    "SpecError",
    "SweepSpec",
    "Uniform",
    "Zip",
    "expand",
    "merge",
    "paired_comparison",
    "read_spec",
    "run_sweep",
    "spec_axes",
    "summarise",
    "sweep",
]
