from typing import ClassVar

import jax.numpy as jnp

from ._base import AbstractErrorSystem, ErrorSignals


class RegulationErrorSystem(AbstractErrorSystem):
    """Regulation to the origin of a control-affine system: `X = x`, `A = f`, `B = g`.

    The reference is ignored (pass any reference; its state is carried but unused).

    Thesis: eq. (2.18)-(2.20), the infinite-horizon regulation problem.
    """

    tracks: ClassVar[None] = None

    def __call__(self, model, plant_state, reference, reference_state):
        g = model.input_matrix(plant_state)
        m = g.shape[1]
        return ErrorSignals(
            state=plant_state,
            drift=model.drift(plant_state),
            input_matrix=g,
            disturbance_matrix=g,
            tracking_error=plant_state,
            # No robust term acts on a regulator: its channel is the input, kept at zero.
            feedback=jnp.zeros(m),
            feedforward=jnp.zeros(m),
            input_map=jnp.eye(m),
            state_blocks=(("x", 0, plant_state.shape[0]),),
        )

    def lumped_uncertainty(self, plant, plant_state, reference, reference_state, disturbance):
        return disturbance
