from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from .. import _checks
from .._linalg import inv_small
from ..plants import rotation
from ._base import AbstractErrorSystem, ErrorSignals


class KinematicErrorSystem(AbstractErrorSystem):
    """Kinematic law and feed-forward for a vessel-type plant `eta' = R(psi) nu`.

    `e_eta = eta - eta_d`, the kinematic law `nu_d = R(psi)^T (eta_d' - b_eta e_eta)` (4.8),
    `e_nu = nu - nu_d`, and the feed-forward `tau_ff = M nu_d' + f(nu_d)` (4.12) with `nu_d'`
    the exact time derivative of `nu_d(eta, eta_d)` along `eta' = R nu`, `eta_d' = h(eta_d)`,
    computed by a JVP. With `tau = tau_ff + u` the learner sees, on `X = [e_nu, e_eta, eta_d]`,
    `X' = F(X) + G_u (u + Delta)` with
    `F = [M^-1 (f(nu_d) - f(e_nu + nu_d)); R(psi) e_nu - b_eta e_eta; h(eta_d)]`,
    `G_u = G_d = [M^-1; 0; 0]` (4.13)-(4.16).

    **Arguments:**

    - `b_eta`: the kinematic gain `beta_eta` (0.5 in the thesis; a scalar or per axis).

    Thesis: eq. (4.6)-(4.16).
    """

    b_eta: Float[Array, "..."] = eqx.field(converter=jnp.asarray)

    tracks: ClassVar[str] = "eta"

    def __check_init__(self):
        _checks.positive("b_eta", self.b_eta)

    def desired_velocity(self, reference, eta: Array, reference_state: Array) -> Array:
        """`nu_d = R(psi)^T (h(eta_d) - b_eta (eta - eta_d))` (4.8)."""
        e_eta = eta - reference_state
        return rotation(eta[2]).T @ (reference.vector_field(reference_state) - self.b_eta * e_eta)

    def __call__(self, model, plant_state, reference, reference_state):
        eta, nu = plant_state.eta, plant_state.nu
        e_eta = eta - reference_state
        eta_dot = rotation(eta[2]) @ nu
        reference_velocity = reference.vector_field(reference_state)
        nu_d, nu_d_dot = jax.jvp(
            lambda e, z: self.desired_velocity(reference, e, z),
            (eta, reference_state),
            (eta_dot, reference_velocity),
        )
        e_nu = nu - nu_d
        m = model.mass_matrix()
        m_inv = inv_small(m)
        f_desired = model.hydrodynamic_forces(nu_d)
        nz = reference_state.shape[0]
        drift = jnp.concatenate(
            [
                m_inv @ (f_desired - model.hydrodynamic_forces(nu)),
                rotation(eta[2]) @ e_nu - self.b_eta * e_eta,
                reference_velocity,
            ]
        )
        input_matrix = jnp.concatenate([m_inv, jnp.zeros((3, 3)), jnp.zeros((nz, 3))])
        return ErrorSignals(
            state=jnp.concatenate([e_nu, e_eta, reference_state]),
            drift=drift,
            input_matrix=input_matrix,
            disturbance_matrix=input_matrix,
            tracking_error=e_eta,
            feedback=e_nu,
            feedforward=m @ nu_d_dot + f_desired,
            input_map=jnp.eye(3),
            state_blocks=(("e_nu", 0, 3), ("e_eta", 3, 6), ("eta_d", 6, 9)),
        )

    def lumped_uncertainty(self, plant, plant_state, reference, reference_state, disturbance):
        """`Delta` itself: it enters through `G_d`, which is what an observer estimates."""
        return disturbance
