"""Disturbance observers."""

from ._base import AbstractObserver, NoObserver
from ._ndo import (
    AbstractObserverGain,
    LinearObserverGain,
    NDOState,
    NonlinearDisturbanceObserver,
)

OBSERVERS = {"none": NoObserver, "ndo": NonlinearDisturbanceObserver}
OBSERVER_GAINS = {"linear": LinearObserverGain}

__all__ = [
    "OBSERVERS",
    "OBSERVER_GAINS",
    "AbstractObserver",
    "AbstractObserverGain",
    "LinearObserverGain",
    "NDOState",
    "NoObserver",
    "NonlinearDisturbanceObserver",
]
