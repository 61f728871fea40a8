from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp

from .._custom_types import Array
from .._user_functions import (
    ReadParameters,
    as_arrays,
    checked_once,
    output_shape,
    parameter_shapes,
)
from ._base import AbstractEulerLagrangePlant


def _as_names(value):
    return value if value is None or isinstance(value, str) else tuple(value)


class EulerLagrangeSystem(AbstractEulerLagrangePlant):
    """A user's Euler-Lagrange plant `M(q) q'' + C(q, q') q' + G(q) + F(q') + d = tau` of any
    dimension, from plain JAX functions.

    Every function takes the plant's `parameters` as its last argument; they are array
    leaves, so a sweep or a tuning run can vary them (`plant.parameters.m`).

    **Arguments:**

    - `dimension`: `n`, the number of generalised coordinates.
    - `M`: `M(q, parameters) -> (n, n)`, symmetric positive definite.
    - `parameters`: a dict of named arrays, passed to every function (default none).
    - `C`: `C(q, q', parameters) -> (n, n)`. None (the default) derives it from
      `M` by the Christoffel symbols of the first kind, `C_kj = sum_i 1/2 (dM_kj/dq_i +
      dM_ki/dq_j - dM_ij/dq_k) q'_i` (by forward-mode autodiff), the choice for which
      `M' - 2C` is skew symmetric.
    - `G`: `G(q, parameters) -> (n,)`; None: zero.
    - `F`: `F(q', parameters) -> (n,)`; None: zero.
    - `labels`: the names of the coordinates for the trajectory and the figures, one per
      coordinate or a symbol they are numbered after (None: `q1, ..., qn`).
    - `units`: the unit of the coordinates, one for all or one per coordinate (`"rad"`,
      `"m"`); the velocities are in that unit per second and the generalised forces in N m
      (on an angle in rad) or N (on a length in m). None: not stated.

    Thesis: eq. (3.1), with the properties (3.2).
    """

    dimension: int = eqx.field(static=True)
    M: Callable = eqx.field(static=True)
    parameters: dict[str, Array] = eqx.field(converter=as_arrays, default_factory=dict)
    C: Callable | None = eqx.field(static=True, default=None)
    G: Callable | None = eqx.field(static=True, default=None)
    F: Callable | None = eqx.field(static=True, default=None)
    labels: str | tuple[str, ...] | None = eqx.field(static=True, default=None, converter=_as_names)
    units: str | tuple[str, ...] | None = eqx.field(static=True, default=None, converter=_as_names)

    def __check_init__(self):
        if isinstance(self.dimension, bool) or not (
            isinstance(self.dimension, int) and self.dimension > 0
        ):
            raise ValueError(f"dimension: must be a positive integer, got {self.dimension!r}")
        for name in ("M", "C", "G", "F"):
            fn = getattr(self, name)
            if not (fn is None and name != "M") and not callable(fn):
                raise ValueError(f"{name}: must be a function, got {fn!r}")
        n = self.dimension
        functions = (self.M, self.C, self.G, self.F)
        shapes = parameter_shapes(self.parameters)
        checked_once(self._check_functions, type(self), n, *functions, shapes)
        for name, names in (("labels", self.labels), ("units", self.units)):
            if names is None or isinstance(names, str):
                continue
            if not all(isinstance(x, str) for x in names):
                raise ValueError(f"{name}: must be a list of strings, got {names!r}")
            if len(names) != n:
                raise ValueError(
                    f"{name}: must have {n} entries (one per coordinate), got {len(names)}"
                )

    def _check_functions(self) -> None:
        """Each function's output shape on a `q` of the plant's dimension (abstractly), and
        every parameter read by one of them."""
        n = self.dimension
        q = jax.ShapeDtypeStruct((n,), jnp.float64)
        read = ReadParameters(self.parameters)
        expected = {
            "M": ((n, n), lambda q: self.M(q, read)),
            "C": ((n, n), lambda q: self.C(q, q, read)),
            "G": ((n,), lambda q: self.G(q, read)),
            "F": ((n,), lambda q: self.F(q, read)),
        }
        for name, (shape, call) in expected.items():
            if getattr(self, name) is None:
                continue
            got = output_shape(name, call, q, f"q of shape ({n},)")
            if got != shape:
                raise ValueError(f"{name}: must return shape {shape}, got {got}")
        read.refuse_unread(", ".join(name for name in expected if getattr(self, name)))

    @property
    def dof(self) -> int:
        return self.dimension

    def mass_matrix(self, q):
        return self.M(q, self.parameters)

    def coriolis_matrix(self, q, dq):
        if self.C is not None:
            return self.C(q, dq, self.parameters)
        # dM[k, j, i] = dM_kj / dq_i
        dm = jax.jacfwd(self.mass_matrix)(q)
        christoffel = 0.5 * (dm + jnp.swapaxes(dm, 1, 2) - jnp.transpose(dm, (2, 1, 0)))
        return christoffel @ dq

    def gravity(self, q):
        if self.G is None:
            return jnp.zeros(self.dimension, q.dtype)
        return self.G(q, self.parameters)

    def friction(self, dq):
        if self.F is None:
            return jnp.zeros(self.dimension, dq.dtype)
        return self.F(dq, self.parameters)
