"""Sweeps as the application runs them: labelled datasets of a sweep's outputs, spec files
(base configs and axes) run block by block into one resumable zarr store, on this machine
or a Dask cluster, stores merged and exported as netCDF, and their figures."""

from ._chunks import export as export
from ._chunks import merge as merge
from ._chunks import run_sweep as run_sweep
from ._labelled import labelled as labelled
from ._labelled import sweep_dataset as sweep_dataset
from ._spec import SpecError as SpecError
from ._spec import SweepSpec as SweepSpec
from ._spec import expand as expand
from ._spec import read_spec as read_spec
from ._spec import spec_axes as spec_axes
from ._summary import paired_comparison as paired_comparison
from ._summary import summarise as summarise
