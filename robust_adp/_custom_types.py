"""Shared jaxtyping aliases."""

from jaxtyping import Array, ArrayLike, Float, PyTree

Scalar = Float[Array, ""]
ScalarLike = float | Float[ArrayLike, ""]
Vector = Float[Array, " n"]
Matrix = Float[Array, "n m"]

__all__ = ["Array", "ArrayLike", "Float", "Matrix", "PyTree", "Scalar", "ScalarLike", "Vector"]
