"""Closed-form small linear algebra.

XLA lowers `jnp.linalg.solve`/`inv` on 2x2 and 3x3 matrices to LAPACK calls whose per-call
overhead dominates a batched right-hand side (measured: DESIGN.md section 4). For the sizes the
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
