"""Checks a Module runs on its parameters when it is built (`__check_init__`).

Each raises `ValueError("<field>: <what is wrong>")`, naming the field as the constructor spells
it. Values that are not concrete (tracers, when a Module is rebuilt under `jit` or `vmap`) are
not checked: the checks guard construction from user input, not traced code.
"""

import jax
import numpy as np


def concrete(value) -> np.ndarray | None:
    """`value` as a NumPy array, or None when it is traced or not numeric."""
    if isinstance(value, jax.core.Tracer):
        return None
    try:
        array = np.asarray(value)
    except (TypeError, ValueError):
        return None
    if array.dtype == object or not np.issubdtype(array.dtype, np.number):
        return None
    return array


def show(array: np.ndarray) -> str:
    return np.array2string(array, separator=", ", threshold=12)


def finite(name: str, value) -> None:
    array = concrete(value)
    if array is not None and not np.all(np.isfinite(array)):
        raise ValueError(f"{name}: must be finite, got {show(array)}")


def positive(name: str, value) -> None:
    """Every entry finite and > 0."""
    finite(name, value)
    array = concrete(value)
    if array is not None and not np.all(array > 0):
        raise ValueError(f"{name}: must be positive, got {show(array)}")


def non_negative(name: str, value) -> None:
    finite(name, value)
    array = concrete(value)
    if array is not None and not np.all(array >= 0):
        raise ValueError(f"{name}: must be non-negative, got {show(array)}")


def shape(name: str, value, expected: tuple, what: str = "") -> None:
    """`value.shape == expected` (entries None match any size)."""
    array = concrete(value)
    if array is None:
        return
    fits = array.ndim == len(expected) and all(
        e is None or e == s for e, s in zip(expected, array.shape, strict=True)
    )
    if not fits:
        want = "(" + ", ".join("n" if e is None else str(e) for e in expected) + ")"
        if len(expected) == 1:
            want = want[:-1] + ",)"
        raise ValueError(f"{name}: must have shape {want}{what}, got {array.shape}")


def square(name: str, value) -> None:
    array = concrete(value)
    if array is not None and (array.ndim != 2 or array.shape[0] != array.shape[1]):
        raise ValueError(f"{name}: must be a square matrix, got shape {array.shape}")


def symmetric_positive_definite(name: str, value) -> None:
    square(name, value)
    finite(name, value)
    array = concrete(value)
    if array is None:
        return
    scale = max(1.0, float(np.abs(array).max()))
    if not np.allclose(array, array.T, rtol=0, atol=1e-12 * scale):
        raise ValueError(f"{name}: must be symmetric")
    smallest = np.linalg.eigvalsh(array)[0]
    if smallest <= 0:
        raise ValueError(f"{name}: must be positive definite (smallest eigenvalue {smallest:.3g})")


def one_of(name: str, value, choices) -> None:
    if value not in choices:
        raise ValueError(f"{name}: must be one of {list(choices)}, got {value!r}")


def boolean(name: str, value) -> None:
    if not isinstance(value, bool):
        raise ValueError(f"{name}: must be true or false, got {value!r}")
