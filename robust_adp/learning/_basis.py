import abc
import itertools
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._custom_types import Array


def _needs(basis, state, size: int, exact: bool = True) -> None:
    """A basis written for a state of `size` entries refuses another size (JAX would clamp
    out-of-range indices silently)."""
    n = state.shape[0]
    if n < size or (exact and n != size):
        raise ValueError(
            f"basis: {type(basis).__name__} needs X of size {'' if exact else 'at least '}"
            f"{size}, got {n}"
        )


def monomial(names: Sequence[str], factors: Sequence[int]) -> str:
    """The label of the product of `X[i]` over `factors` (equal indices adjacent, as
    `itertools.combinations_with_replacement` gives them): each name once, with its power
    where above one, `names[i]` naming `X[i]` (`(0, 0, 2)`: `e_q1^2 s_q1`)."""
    parts = []
    for index, group in itertools.groupby(factors):
        power = len(list(group))
        parts.append(names[index] + (f"^{power}" if power > 1 else ""))
    return " ".join(parts)


class AbstractBasis(eqx.Module):
    """Basis `psi(X)` of a linearly parametrised value function `V = W' psi(X)`.

    The Jacobian `dpsi/dX` comes from forward-mode autodiff, so a basis is one function.
    `term_labels` names the terms, so that each weight can be labelled by the term it
    multiplies.

    Thesis: eq. (2.11), (3.18), (3.20).
    """

    @abc.abstractmethod
    def __call__(self, state: Array) -> Array:
        """`psi(X)`, shape `(N,)`."""

    @property
    @abc.abstractmethod
    def size(self) -> int:
        """`N`, the number of basis functions."""

    def jacobian(self, state: Array) -> Array:
        """`dpsi/dX`, shape `(N, n)`."""
        return jax.jacfwd(self.__call__)(state)

    def term_labels(self, state_labels: Sequence[str]) -> tuple[str, ...] | None:
        """The `N` terms of `psi` by name, given one label per component of `X`
        (`e_q1, e_q2, s_q1, ...`); None where the basis does not name them."""
        return None


class ThesisArmBasis(AbstractBasis):
    """The arm study's eight terms in `x = [e1, s]` and `cos q2`, `q2 = q_ref2 - e1_2`.

    `psi = [x1^2, x1 x2, x2^2, x3^2, x3^2 cos q2, x3 x4, x3 x4 cos q2, x4^2]` on
    `X = [e1, s, q_ref]`; with it the value function `V = e1' P e1 + 1/2 s' M(q) s` is
    `W = [2, -4, 3, 2.5, 1, 1, 1, 0.5]`.

    Thesis: eq. (3.37)-(3.39).
    """

    @property
    def size(self) -> int:
        return 8

    def term_labels(self, state_labels):
        # cos q2 is the arm's own joint angle, cos(q_ref2 - e1_2), whatever X's labels.
        x1, x2, x3, x4 = state_labels[:4]
        return (
            f"{x1}^2",
            f"{x1} {x2}",
            f"{x2}^2",
            f"{x3}^2",
            f"{x3}^2 cos q2",
            f"{x3} {x4}",
            f"{x3} {x4} cos q2",
            f"{x4}^2",
        )

    def __call__(self, state):
        _needs(self, state, 6)
        x1, x2, x3, x4 = state[0], state[1], state[2], state[3]
        c2 = jnp.cos(state[5] - state[1])
        return jnp.stack([x1**2, x1 * x2, x2**2, x3**2, x3**2 * c2, x3 * x4, x3 * x4 * c2, x4**2])


class ThesisVesselBasis(AbstractBasis):
    """The vessel study's twelve terms on `X = [e_nu, e_eta, eta_d]` (1-based `X1..X9`).

    `psi = [X1^2, X1 X2, X1 X3, X2^2, X2 X3, X3^2,
    X1^2 X7^2, X2^2 X8^2, X3^2 X9^2, X1^2 X4^2, X2^2 X5^2, X3^2 X6^2]`.

    Thesis: eq. (4.30).
    """

    @property
    def size(self) -> int:
        return 12

    def term_labels(self, state_labels):
        pairs = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
        pairs += [(0, 0, 6, 6), (1, 1, 7, 7), (2, 2, 8, 8), (0, 0, 3, 3), (1, 1, 4, 4)]
        pairs += [(2, 2, 5, 5)]
        return tuple(monomial(state_labels, factors) for factors in pairs)

    def __call__(self, state):
        _needs(self, state, 9)
        x = state
        return jnp.stack(
            [
                x[0] ** 2,
                x[0] * x[1],
                x[0] * x[2],
                x[1] ** 2,
                x[1] * x[2],
                x[2] ** 2,
                x[0] ** 2 * x[6] ** 2,
                x[1] ** 2 * x[7] ** 2,
                x[2] ** 2 * x[8] ** 2,
                x[0] ** 2 * x[3] ** 2,
                x[1] ** 2 * x[4] ** 2,
                x[2] ** 2 * x[5] ** 2,
            ]
        )


class QuadraticBasis(AbstractBasis):
    """All monomials `x_i x_j`, `i <= j`, of the first `dim` state components, row by row:
    `[x_1^2, x_1 x_2, ..., x_1 x_dim, x_2^2, x_2 x_3, ..., x_dim^2]` (the weights' order).

    **Arguments:**

    - `dim`: how many leading components of the state `X` the monomials are of.
    """

    dim: int = eqx.field(static=True)

    @property
    def size(self) -> int:
        return self.dim * (self.dim + 1) // 2

    def term_labels(self, state_labels):
        pairs = itertools.combinations_with_replacement(range(self.dim), 2)
        return tuple(monomial(state_labels, factors) for factors in pairs)

    def __call__(self, state):
        _needs(self, state, self.dim, exact=False)
        x = state[: self.dim]
        rows, cols = jnp.triu_indices(self.dim)
        return x[rows] * x[cols]


class FunctionBasis(AbstractBasis):
    """A user's basis: any JAX function `psi(X) -> (N,)`; its Jacobian by autodiff.

    **Arguments:**

    - `function`: `psi(X) -> (N,)` (a config names it as `"module:function"`).
    - `num_terms`: `N`.
    - `names`: the `N` terms by name, for the weights' labels (None: the weights are
      numbered `W1, ..., WN`).
    """

    function: Callable[[Array], Array] = eqx.field(static=True)
    num_terms: int = eqx.field(static=True)
    names: tuple[str, ...] | None = eqx.field(
        static=True, default=None, converter=lambda names: None if names is None else tuple(names)
    )

    def __check_init__(self):
        if not callable(self.function):
            raise ValueError(f"function: must be a function, got {self.function!r}")
        if isinstance(self.num_terms, bool) or not (
            isinstance(self.num_terms, int) and self.num_terms > 0
        ):
            raise ValueError(f"num_terms: must be a positive integer, got {self.num_terms!r}")
        if self.names is not None:
            if not all(isinstance(name, str) and name for name in self.names):
                raise ValueError(f"names: must be a list of non-empty strings, got {self.names!r}")
            if len(self.names) != self.num_terms:
                raise ValueError(
                    f"names: must have num_terms = {self.num_terms} entries, got {len(self.names)}"
                )
            if len(set(self.names)) != len(self.names):
                raise ValueError(f"names: names a term twice, got {list(self.names)}")

    @property
    def size(self) -> int:
        return self.num_terms

    def term_labels(self, state_labels):
        return self.names

    def __call__(self, state):
        psi = self.function(state)
        if psi.shape != (self.num_terms,):
            raise ValueError(
                f"function: returned shape {psi.shape}, num_terms says ({self.num_terms},)"
            )
        return psi


class PolynomialBasis(AbstractBasis):
    """All monomials of total degree `min_degree..degree` in the chosen components of `X`,
    by degree, then in the order of `itertools.combinations_with_replacement`: for
    `variables = (0, 1)`, degrees 2..3, `[x0^2, x0 x1, x1^2, x0^3, x0^2 x1, x0 x1^2, x1^3]`.
    Each term is labelled the same way from the labels of `X`'s components (`e_q1^2`,
    `e_q1 s_q2`, ...: `term_labels`).

    A value function `V = W' psi` that is a polynomial in those components is represented
    exactly (degree 2 over `e` is the quadratic form of a linear-quadratic problem).

    **Arguments:**

    - `variables`: indices into `X` (0-based).
    - `degree`: the highest total degree.
    - `min_degree`: the lowest (default 2: `V` has no constant or linear part at an
      equilibrium where it is minimal).
    """

    variables: tuple[int, ...] = eqx.field(static=True, converter=tuple)
    degree: int = eqx.field(static=True)
    min_degree: int = eqx.field(static=True, default=2)

    def __check_init__(self):
        if not self.variables or any(
            isinstance(v, bool) or not isinstance(v, int) or v < 0 for v in self.variables
        ):
            raise ValueError(
                f"variables: must be a non-empty list of indices into X, got {list(self.variables)}"
            )
        if len(set(self.variables)) != len(self.variables):
            raise ValueError(f"variables: lists an index twice, got {list(self.variables)}")
        for name in ("degree", "min_degree"):
            value = getattr(self, name)
            if isinstance(value, bool) or not (isinstance(value, int) and value >= 1):
                raise ValueError(f"{name}: must be a positive integer, got {value!r}")
        if self.min_degree > self.degree:
            raise ValueError(
                f"min_degree: must be at most degree = {self.degree}, got {self.min_degree}"
            )

    def term_labels(self, state_labels):
        return tuple(
            monomial(state_labels, factors)
            for d in range(self.min_degree, self.degree + 1)
            for factors in itertools.combinations_with_replacement(self.variables, d)
        )

    def _monomials(self) -> list[np.ndarray]:
        return [
            np.array(list(itertools.combinations_with_replacement(self.variables, d)))
            for d in range(self.min_degree, self.degree + 1)
        ]

    @property
    def size(self) -> int:
        return sum(len(m) for m in self._monomials())

    def __call__(self, state):
        _needs(self, state, max(self.variables) + 1, exact=False)
        # Products of gathered entries, not powers: d(x^0)/dx at x = 0 would be 0 * inf.
        return jnp.concatenate([jnp.prod(state[m], axis=1) for m in self._monomials()])
