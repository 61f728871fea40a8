"""Batch sweeps over config leaves: grids, zips and Monte Carlo, vmapped and sharded."""

from ._engine import STATUS, merge, run_sweep, summarise
from ._spec import SpecError, SweepSpec, expand, read_spec

__all__ = [
    "STATUS",
    "SpecError",
    "SweepSpec",
    "expand",
    "merge",
    "read_spec",
    "run_sweep",
    "summarise",
]
