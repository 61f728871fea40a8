"""What the recorded signals are (long names, units, labels, dimensions), declared per
component class for the trajectory dataset's attributes and the figures."""

from ._declared import controller_observables as controller_observables
from ._declared import error_system_observables as error_system_observables
from ._declared import learner_observables as learner_observables
from ._declared import mechanical_observables as mechanical_observables
from ._declared import observer_observables as observer_observables
from ._declared import plant_observables as plant_observables
from ._declared import reference_observables as reference_observables
from ._declared import reference_position as reference_position
from ._observable import CONVENTIONS as CONVENTIONS
from ._observable import WEIGHT as WEIGHT
from ._observable import Dimension as Dimension
from ._observable import Observable as Observable
from ._observable import Observables as Observables
from ._observable import concatenated as concatenated
