import abc

import equinox as eqx

from .._custom_types import Array, PyTree
from ..plants import AbstractPlant
from ..references import AbstractReference


class ErrorSignals(eqx.Module):
    """What an error system hands to the controllers, learner and observer.

    The learner and observer see the autonomous control-affine model
    `X' = drift(X) + input_matrix(X) u + disturbance_matrix(X) Delta`; the plant receives
    `feedforward + input_map @ u` plus what the robust controller and probing add.
    """

    state: Array  # X
    drift: Array  # A(X) / F(X)
    input_matrix: Array  # B(X) / G_u(X)
    disturbance_matrix: Array  # G_d(X)
    tracking_error: Array  # the error the metrics report
    feedback: Array  # the error the robust controller acts on
    feedforward: Array  # plant-frame feed-forward input
    input_map: Array  # learner-frame u -> plant-frame input
    # Named consecutive blocks of X, `(name, start, stop)`, for weights placed on parts of X.
    state_blocks: tuple[tuple[str, int, int], ...] = eqx.field(static=True, default=())


class AbstractErrorSystem(eqx.Module):
    """Maps plant and reference states to error coordinates and the learner's model.

    `tracks` names the field of the plant state that the reference position is compared
    with (`"q"`); None where the reference is no plant coordinate (regulation)."""

    tracks: eqx.AbstractClassVar[str | None]

    @abc.abstractmethod
    def __call__(
        self,
        model: AbstractPlant,
        plant_state: PyTree,
        reference: AbstractReference,
        reference_state: Array,
    ) -> ErrorSignals:
        """Error signals, with the learner's model built from the nominal `model`."""

    @abc.abstractmethod
    def lumped_uncertainty(
        self,
        plant: AbstractPlant,
        plant_state: PyTree,
        reference: AbstractReference,
        reference_state: Array,
        disturbance: Array,
    ) -> Array:
        """The true term a robust controller or observer estimates (for diagnostics)."""
