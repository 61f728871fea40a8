import abc
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp

from .. import _checks
from .._custom_types import Array, PyTree
from .._linalg import solve_small


class AbstractPlant(eqx.Module):
    """A controlled plant `x' = vector_field(x, input, disturbance)`.

    Each plant documents how its disturbance enters; the composer only passes it through.
    `state_type` is the Module of its state, built from keyword arrays (a config's `[initial]`
    table); None where the state is a plain array.
    """

    state_type: eqx.AbstractClassVar[type | None]

    @abc.abstractmethod
    def vector_field(self, state: PyTree, control_input: Array, disturbance: Array) -> PyTree:
        """Time derivative of the plant state."""

    @abc.abstractmethod
    def check_state(self, state: PyTree) -> None:
        """Raise `ValueError` (before tracing) if `state` has the wrong structure or shape,
        or if the plant cannot start from it (what it can check of itself there, such as an
        Euler-Lagrange plant's inertia `M(q0)`). The loop calls it with its initial state
        when it is built, and a sweep with each variant's."""


class MechanicalState(eqx.Module):
    """Generalised coordinates `q` and velocities `dq` of a mechanical plant."""

    q: Array = eqx.field(converter=jnp.asarray)
    dq: Array = eqx.field(converter=jnp.asarray)


class AbstractEulerLagrangePlant(AbstractPlant):
    """`M(q) q'' + C(q, q') q' + G(q) + F(q') + d = tau`.

    The disturbance `d` enters on the left-hand side, with the sign the thesis uses.

    Thesis: eq. (3.1), with the properties (3.2).
    """

    @abc.abstractmethod
    def mass_matrix(self, q: Array) -> Array:
        """Inertia matrix `M(q)`, symmetric positive definite."""

    @abc.abstractmethod
    def coriolis_matrix(self, q: Array, dq: Array) -> Array:
        """Coriolis/centripetal matrix `C(q, q')` with `M' - 2C` skew symmetric."""

    @abc.abstractmethod
    def gravity(self, q: Array) -> Array:
        """Gravity torques `G(q)`."""

    @abc.abstractmethod
    def friction(self, dq: Array) -> Array:
        """Friction torques `F(q')`."""

    state_type: ClassVar[type] = MechanicalState

    @property
    @abc.abstractmethod
    def dof(self) -> int:
        """Number of generalised coordinates."""

    def vector_field(
        self, state: MechanicalState, control_input: Array, disturbance: Array
    ) -> MechanicalState:
        q, dq = state.q, state.dq
        forces = (
            control_input
            - self.coriolis_matrix(q, dq) @ dq
            - self.gravity(q)
            - self.friction(dq)
            - disturbance
        )
        return MechanicalState(q=dq, dq=solve_small(self.mass_matrix(q), forces))

    def check_state(self, state: PyTree) -> None:
        """The state's type and shapes, and `M(q0)` symmetric positive definite (3.2) at its
        coordinates `q0` (where they and the plant's parameters are concrete)."""
        if not isinstance(state, MechanicalState):
            raise ValueError(f"{type(self).__name__} needs a MechanicalState, got {type(state)}")
        for name in ("q", "dq"):
            shape = jnp.shape(getattr(state, name))
            if shape != (self.dof,):
                raise ValueError(f"initial.{name}: must have shape ({self.dof},), got {shape}")
        q0 = _checks.concrete(state.q)
        if q0 is None:
            return
        mass = _checks.concrete(_mass_matrix_at(self, q0))
        if mass is None:
            return
        try:
            _checks.symmetric_positive_definite("M(q0)", mass)
        except ValueError as error:
            raise ValueError(f"{error} at q0 = {_checks.show(q0)}") from None


# Compiled once per plant structure: a sweep checks every variant's M(q0) (op by op, an
# autodiff M took milliseconds per variant).
_mass_matrix_at = eqx.filter_jit(lambda plant, q: plant.mass_matrix(q))
