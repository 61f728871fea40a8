from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .. import _checks
from .._linalg import inv_small
from ._base import AbstractErrorSystem, ErrorSignals


class SlidingVariableErrorSystem(AbstractErrorSystem):
    """Sliding variable `s = e1' + a1 e1` for an Euler-Lagrange plant, `e1 = q_ref - q`.

    With `tau = eps - u + n` the sliding dynamics (3.5) become `M s' = -C s + u + (f + d - eps)`,
    so the learner sees the autonomous model on `X = [e1, s, z]` (`z` the reference state):
    `A(X) = [-a1 e1 + s; -M(q)^-1 C(q, q') s; h(z)]`, `B(X) = [0; M(q)^-1; 0]`, with
    `q = q_ref - e1` and `q' = q_ref' + a1 e1 - s`. The learner's `u` enters the torque with a
    minus sign.

    **Arguments:**

    - `a1`: the sliding gain matrix `alpha_1` (positive definite). The thesis prints
      `[[15.6, 10.6], [10.6, 10.6]]`; with `a1_22 = 10.4` the stated value function solves the
      HJB exactly (docs/equations.md, interpretation choices), so configs default to 10.4.

    Thesis: eq. (3.3), (3.5)-(3.6), (3.9), (3.11)-(3.13).
    """

    a1: Float[Array, "n n"] = eqx.field(converter=jnp.asarray)

    tracks: ClassVar[str] = "q"

    def __check_init__(self):
        _checks.square("a1", self.a1)
        _checks.finite("a1", self.a1)
        a1 = _checks.concrete(self.a1)
        if a1 is not None and np.linalg.eigvals(a1).real.min() <= 0:
            raise ValueError("a1: must have eigenvalues with positive real part")

    def __call__(self, model, plant_state, reference, reference_state):
        ref = reference.signals(reference_state)
        e1 = ref.position - plant_state.q
        de1 = ref.velocity - plant_state.dq
        s = de1 + self.a1 @ e1
        n = e1.shape[0]
        nz = reference_state.shape[0]
        m_inv = inv_small(model.mass_matrix(plant_state.q))
        coriolis = model.coriolis_matrix(plant_state.q, plant_state.dq)
        drift = jnp.concatenate(
            [-self.a1 @ e1 + s, -m_inv @ (coriolis @ s), reference.vector_field(reference_state)]
        )
        input_matrix = jnp.concatenate([jnp.zeros((n, n)), m_inv, jnp.zeros((nz, n))])
        return ErrorSignals(
            state=jnp.concatenate([e1, s, reference_state]),
            drift=drift,
            input_matrix=input_matrix,
            disturbance_matrix=input_matrix,
            tracking_error=e1,
            feedback=s,
            feedforward=jnp.zeros(n),
            input_map=-jnp.eye(n),
            state_blocks=(("e1", 0, n), ("s", n, 2 * n), ("q_ref", 2 * n, 2 * n + nz)),
        )

    def lumped_uncertainty(self, plant, plant_state, reference, reference_state, disturbance):
        """`f + d` with `f = M (q_ref'' + a1 e1') + C (q_ref' + a1 e1) + G + F` (3.6)."""
        q, dq = plant_state.q, plant_state.dq
        ref = reference.signals(reference_state)
        e1 = ref.position - q
        de1 = ref.velocity - dq
        f = (
            plant.mass_matrix(q) @ (ref.acceleration + self.a1 @ de1)
            + plant.coriolis_matrix(q, dq) @ (ref.velocity + self.a1 @ e1)
            + plant.gravity(q)
            + plant.friction(dq)
        )
        return f + disturbance
