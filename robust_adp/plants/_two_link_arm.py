import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .. import _checks
from ._base import AbstractEulerLagrangePlant


class TwoLinkArm(AbstractEulerLagrangePlant):
    """Planar two-link robot arm.

    `M = [[z1 + 2 z2 cos q2, z3 + z2 cos q2], [z3 + z2 cos q2, z3]]`,
    `C = [[-z2 sin q2 q2', -z2 sin q2 (q1' + q2')], [z2 sin q2 q1', 0]]`,
    `G = [z4 cos q1 + z5 cos(q1 + q2), z5 cos(q1 + q2)]`, friction `F = fv * q'` (viscous; the
    thesis gives none, so the default is zero).

    **Arguments:**

    - `zeta`: the five lumped parameters `(z1, ..., z5)`; the thesis uses `(5, 1, 1, 1.2, g)`.
    - `viscous_friction`: per-joint viscous friction coefficients `fv`.

    Thesis: eq. (3.30)-(3.31).
    """

    zeta: Float[Array, "5"] = eqx.field(converter=jnp.asarray)
    viscous_friction: Float[Array, "2"] = eqx.field(
        converter=jnp.asarray, default_factory=lambda: jnp.zeros(2)
    )

    def __check_init__(self):
        _checks.shape("zeta", self.zeta, (5,))
        _checks.finite("zeta", self.zeta)
        _checks.shape("viscous_friction", self.viscous_friction, (2,))
        _checks.non_negative("viscous_friction", self.viscous_friction)
        zeta = _checks.concrete(self.zeta)
        if zeta is not None:
            z1, z2, z3 = zeta[:3]
            # M(q2) is positive definite for every q2 iff z3 > 0 and det M > 0 at cos q2 = +-1.
            if z3 <= 0 or z1 * z3 - z3**2 - z2**2 <= 0 or z1 <= 2 * abs(z2):
                raise ValueError(
                    "zeta: gives an inertia matrix that is not positive definite for all q2"
                )

    @property
    def dof(self) -> int:
        return 2

    def mass_matrix(self, q):
        z1, z2, z3 = self.zeta[0], self.zeta[1], self.zeta[2]
        c2 = jnp.cos(q[1])
        m12 = z3 + z2 * c2
        return jnp.array([[z1 + 2 * z2 * c2, m12], [m12, z3]])

    def coriolis_matrix(self, q, dq):
        z2s = self.zeta[1] * jnp.sin(q[1])
        return jnp.array([[-z2s * dq[1], -z2s * (dq[0] + dq[1])], [z2s * dq[0], 0.0 * dq[0]]])

    def gravity(self, q):
        z4, z5 = self.zeta[3], self.zeta[4]
        c12 = jnp.cos(q[0] + q[1])
        return jnp.array([z4 * jnp.cos(q[0]) + z5 * c12, z5 * c12])

    def friction(self, dq):
        return self.viscous_friction * dq
