"""Disturbance observers."""

from ._base import AbstractObserver, NoObserver
from ._ndo import (
    AbstractObserverGain,
    LinearObserverGain,
    NDOState,
    NonlinearDisturbanceObserver,
)

OBSERVERS = {"none": NoObserver, "ndo": NonlinearDisturbanceObserver}

__all__ = [
    "OBSERVERS",
    "AbstractObserver",
    "AbstractObserverGain",
    "LinearObserverGain",
    "NDOState",
    "NoObserver",
    "NonlinearDisturbanceObserver",
]
