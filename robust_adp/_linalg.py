"""Closed-form small linear algebra.

XLA lowers `jnp.linalg.solve`/`inv` on 2x2 and 3x3 matrices to LAPACK calls whose per-call
overhead dominates a batched right-hand side (measured: benchmarks/step_cost.py). For the sizes the
plants here use, the adjugate formula is exact, branch-free and vectorises; larger sizes fall
back to LAPACK.
"""

import jax.numpy as jnp

from ._custom_types import Array


def inv_small(matrix: Array) -> Array:
    """Inverse of a square matrix, written out for n <= 3."""
    n = matrix.shape[-1]
    if n == 1:
        return 1.0 / matrix
    if n == 2:
        a, b = matrix[0, 0], matrix[0, 1]
        c, d = matrix[1, 0], matrix[1, 1]
        det = a * d - b * c
        return jnp.array([[d, -b], [-c, a]]) / det
    if n == 3:
        m = matrix
        cof = jnp.array(
            [
                [
                    m[1, 1] * m[2, 2] - m[1, 2] * m[2, 1],
                    m[0, 2] * m[2, 1] - m[0, 1] * m[2, 2],
                    m[0, 1] * m[1, 2] - m[0, 2] * m[1, 1],
                ],
                [
                    m[1, 2] * m[2, 0] - m[1, 0] * m[2, 2],
                    m[0, 0] * m[2, 2] - m[0, 2] * m[2, 0],
                    m[0, 2] * m[1, 0] - m[0, 0] * m[1, 2],
                ],
                [
                    m[1, 0] * m[2, 1] - m[1, 1] * m[2, 0],
                    m[0, 1] * m[2, 0] - m[0, 0] * m[2, 1],
                    m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0],
                ],
            ]
        )
        det = m[0, 0] * cof[0, 0] + m[0, 1] * cof[1, 0] + m[0, 2] * cof[2, 0]
        return cof / det
    return jnp.linalg.inv(matrix)


def solve_small(matrix: Array, rhs: Array) -> Array:
    """Solve `matrix @ x = rhs` for a small square matrix (see `inv_small`)."""
    if matrix.shape[-1] <= 3:
        return inv_small(matrix) @ rhs
    return jnp.linalg.solve(matrix, rhs)


def left_inverse(matrix: Array) -> Array:
    """`(A' A)^-1 A'` of a tall full-column-rank `A` (the inverse where `A` is square)."""
    return inv_small(matrix.T @ matrix) @ matrix.T


def definiteness_margin(matrix: Array) -> Array:
    """A cheap stand-in for `eigvalsh(matrix)[0]` of a symmetric matrix in an event condition.

    Symmetric Gaussian elimination (no pivoting) gives the pivots `d_1..d_n` and the unit
    lower-triangular `L` of `matrix = L D L'`; with `x = L'^-1 e_n` the Rayleigh quotient of
    `x` is `r = d_n / |x|^2` (one step of inverse iteration from `e_n`). The result is
    `min(d_1, ..., d_{n-1}, r)`. For a positive definite matrix every term is at least the
    smallest eigenvalue; all are positive exactly when the matrix is positive definite
    (Sylvester), so the result has the sign of the smallest eigenvalue. Where that eigenvalue
    is zero, `x` is its eigenvector: the result is zero too, with the eigenvalue's derivative.
    (The pivot `d_n` alone can be steeper by the inverse square of the eigenvector's last
    entry: 3000 times on the arm's covariance, which defeats a root finder's tolerance on the
    function value.) Away from zero it can exceed the eigenvalue a lot, so its roots are for
    bisection, not Newton.

    Written out as array operations: `eigvalsh` is a LAPACK call per evaluation. Once a pivot
    is not positive the elimination leaves the rest unchanged (the sign is settled), so the
    result stays finite.
    """
    n = matrix.shape[-1]
    pivots, multipliers = [], []
    rest = matrix
    for _ in range(n):
        pivot = rest[0, 0]
        column = rest[1:, 0]
        positive = pivot > 0
        multiplier = jnp.where(positive, column / jnp.where(positive, pivot, 1.0), 0.0)
        pivots.append(pivot)
        multipliers.append(multiplier)
        rest = rest[1:, 1:] - jnp.outer(multiplier, column)
    x = [jnp.ones((), matrix.dtype)]  # x_n, ..., x_1 of L' x = e_n, back-substituted
    for k in range(n - 2, -1, -1):
        x.insert(0, -multipliers[k] @ jnp.stack(x))
    rayleigh = pivots[-1] / jnp.sum(jnp.stack(x) ** 2)
    return jnp.min(jnp.stack(pivots[:-1] + [rayleigh]))
