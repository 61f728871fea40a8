"""Disturbance observers."""

from ._base import AbstractObserver, NoObserver

OBSERVERS = {"none": NoObserver}

__all__ = ["OBSERVERS", "AbstractObserver", "NoObserver"]
