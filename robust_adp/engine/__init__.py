"""The engine: integrating a closed loop with diffrax (`simulate`), many variants in lockstep
(`simulate_lockstep`), the solvers, the settings of a run, and the compiled calls of batches
and tunings (`compile_call`, which an application may route through a cache of its own with
`set_compiler`)."""

from .._read_file import NotARegularFile as NotARegularFile
from .._read_file import read_regular_file as read_regular_file
from ._compiled import PreparedCall as PreparedCall
from ._compiled import compile_call as compile_call
from ._compiled import jit_call as jit_call
from ._compiled import set_compiler as set_compiler
from ._jax_setup import configure_jax as configure_jax
from ._jax_setup import with_cpu_devices as with_cpu_devices
from ._lockstep import simulate_lockstep as simulate_lockstep
from ._rk4 import RK4 as RK4
from ._settings import MetricSettings as MetricSettings
from ._settings import SimulationSettings as SimulationSettings
from ._simulate import SOLVERS as SOLVERS
from ._simulate import STATUS as STATUS
from ._simulate import Trajectory as Trajectory
from ._simulate import simulate as simulate
from ._simulate import status_code as status_code
from ._simulate import time_grid as time_grid
from ._tsit5 import UnrolledTsit5 as UnrolledTsit5
