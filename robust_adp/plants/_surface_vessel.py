from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .. import _checks
from .._linalg import solve_small
from ._base import AbstractPlant


class VesselState(eqx.Module):
    """Earth-frame pose `eta = [x, y, psi]` and body-frame velocity `nu = [u, v, r]`."""

    eta: Array = eqx.field(converter=jnp.asarray)
    nu: Array = eqx.field(converter=jnp.asarray)


def rotation(psi: Array) -> Array:
    """`R(psi)`: body-fixed to earth-fixed rotation about the vertical axis (4.3)."""
    c, s = jnp.cos(psi), jnp.sin(psi)
    zero, one = jnp.zeros_like(psi), jnp.ones_like(psi)
    return jnp.array([[c, -s, zero], [s, c, zero], [zero, zero, one]])


class SurfaceVessel(AbstractPlant):
    """Three-degree-of-freedom surface vessel in the horizontal plane.

    `eta' = R(psi) nu`, `M nu' = tau + Delta - C(nu) nu - D(nu) nu` (restoring forces `g = 0`).
    With `M = [[m11, 0, 0], [0, m22, m23], [0, m23, m33]]`, the Coriolis matrix is
    `C = [[0, 0, -(m22 v + m23 r)], [0, 0, m11 u], [m22 v + m23 r, -m11 u, 0]]`, and the damping
    entries are affine in `|u|, |v|, |r|` (plus `u^2` in surge):
    `d11 = a0 + a1 |u| + a2 u^2`, `d22 = b0 + b1 |v| + b2 |r|`, `d23 = c0 + c1 |v| + c2 |r|`,
    `d32 = e0 + e1 |v| + e2 |r|`, `d33 = f0 + f1 |v| + f2 |r|`.

    Provenance: the thesis's (4.25), a 1:75 scale model ship (21 kg, 1.2 m x 0.3 m). Units are
    SI: kg and kg m^2 in `M`, N and N m for `tau` and `Delta`, m/s and rad/s in `nu`.
    The disturbance `Delta` enters with a plus sign (4.1).

    **Arguments:**

    - `inertia`: `M` (symmetric positive definite; thesis `[[20, 0, 0], [0, 19, 0.72],
      [0, 0.72, 2.7]]`).
    - `damping`: the `(5, 3)` coefficients, rows `d11, d22, d23, d32, d33`, columns as above
      (thesis `[[0.72, 1.3, 5.8], [0.86, 36, 3], [-0.1, -2, 2], [-0.1, -5, 3], [6, 4, 4]]`).

    Thesis: eq. (4.1)-(4.3), (4.25).
    """

    inertia: Float[Array, "3 3"] = eqx.field(converter=jnp.asarray)
    damping: Float[Array, "5 3"] = eqx.field(converter=jnp.asarray)

    state_type: ClassVar[type] = VesselState

    def __check_init__(self):
        _checks.shape("inertia", self.inertia, (3, 3))
        _checks.symmetric_positive_definite("inertia", self.inertia)
        _checks.shape("damping", self.damping, (5, 3), " (rows d11, d22, d23, d32, d33)")
        _checks.finite("damping", self.damping)

    def mass_matrix(self) -> Array:
        return self.inertia

    def coriolis_matrix(self, nu: Array) -> Array:
        """`C(nu)` of (4.25), built from `M`."""
        m = self.inertia
        u, v, r = nu[0], nu[1], nu[2]
        a = m[1, 1] * v + m[1, 2] * r
        b = m[0, 0] * u
        zero = jnp.zeros_like(u)
        return jnp.array([[zero, zero, -a], [zero, zero, b], [a, -b, zero]])

    def damping_matrix(self, nu: Array) -> Array:
        """`D(nu)` of (4.25)."""
        k = self.damping
        au, av, ar = jnp.abs(nu[0]), jnp.abs(nu[1]), jnp.abs(nu[2])
        d11 = k[0, 0] + k[0, 1] * au + k[0, 2] * nu[0] ** 2
        d22, d23, d32, d33 = (k[i, 0] + k[i, 1] * av + k[i, 2] * ar for i in range(1, 5))
        zero = jnp.zeros_like(d11)
        return jnp.array([[d11, zero, zero], [zero, d22, d23], [zero, d32, d33]])

    def hydrodynamic_forces(self, nu: Array) -> Array:
        """`f(nu) = C(nu) nu + D(nu) nu` (4.2) with `g = 0`."""
        return (self.coriolis_matrix(nu) + self.damping_matrix(nu)) @ nu

    def vector_field(self, state: VesselState, control_input: Array, disturbance: Array):
        eta_dot = rotation(state.eta[2]) @ state.nu
        forces = control_input + disturbance - self.hydrodynamic_forces(state.nu)
        return VesselState(eta=eta_dot, nu=solve_small(self.inertia, forces))

    def check_state(self, state) -> None:
        if not isinstance(state, VesselState):
            raise ValueError(f"SurfaceVessel needs a VesselState, got {type(state)}")
        for name in ("eta", "nu"):
            shape = jnp.shape(getattr(state, name))
            if shape != (3,):
                raise ValueError(f"initial.{name}: must have shape (3,), got {shape}")
