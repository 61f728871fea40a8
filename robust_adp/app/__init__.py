"""The application on top of the library: configs and plugins (`config`), the command line,
run directories, labelled datasets and stores of sweeps (`sweep`), tuning specs (`tune`),
figures, provenance and the traced-solve cache's configuration.

`import robust_adp` does not import this package; `labelled` turns `robust_adp.sweep`'s
outputs into an `xarray.Dataset`, and `sweep_dataset` runs a sweep into one, on a Dask
cluster too.
"""

from . import config as config
from . import sweep as sweep
from . import tune as tune
from ._cache import use_cache as use_cache
from .observables import Dimension as Dimension
from .observables import Observable as Observable
from .sweep import labelled as labelled
from .sweep import sweep_dataset as sweep_dataset
