import abc

import equinox as eqx
import jax.numpy as jnp

from .._custom_types import Array, PyTree
from ..error_systems import ErrorSignals


class AbstractObserver(eqx.Module):
    """A disturbance observer: estimates `Delta` in `X' = F + G_u u + G_d Delta`.

    The composer asks for the estimate and its compensation `d(X) Delta_hat` (both functions
    of the state only), adds the compensation to the learner's `u`, and then asks for the
    observer dynamics with that total `u`.
    """

    @abc.abstractmethod
    def init(self, signals: ErrorSignals) -> PyTree:
        """Observer state at the initial error signals."""

    @abc.abstractmethod
    def estimate(self, signals: ErrorSignals, state: PyTree) -> Array:
        """`Delta_hat`."""

    @abc.abstractmethod
    def compensation(self, signals: ErrorSignals, estimate: Array) -> Array:
        """Learner-frame compensation `d(X) Delta_hat`."""

    @abc.abstractmethod
    def vector_field(self, signals: ErrorSignals, control: Array, state: PyTree) -> PyTree:
        """Observer state derivative given the total learner-frame control `u`."""


class NoObserver(AbstractObserver):
    """No observer: `Delta_hat = 0`, no compensation."""

    def init(self, signals):
        return None

    def estimate(self, signals, state):
        return jnp.zeros(signals.disturbance_matrix.shape[1])

    def compensation(self, signals, estimate):
        return jnp.zeros(signals.input_matrix.shape[1])

    def vector_field(self, signals, control, state):
        return None
