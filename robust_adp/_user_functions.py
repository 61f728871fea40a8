"""Shared by the components built from a user's plain JAX functions: their parameters and the
abstract evaluation that checks a function before it is traced into a solve."""

from collections.abc import Callable

import jax
import jax.numpy as jnp

from ._custom_types import Array


def as_arrays(parameters) -> dict[str, Array]:
    """A component's `parameters`: a dict of named arrays (leaves that sweeps and gradients
    reach)."""
    return {name: jnp.asarray(value) for name, value in dict(parameters or {}).items()}


def output_shape(name: str, function: Callable, argument, what: str) -> tuple[int, ...]:
    """The shape `function(argument)` returns, evaluated abstractly (nothing is computed);
    a function that fails is a `ValueError` naming the field `name` and the `what` it got."""
    try:
        return jax.eval_shape(function, argument).shape
    except Exception as error:
        text = str(error).strip().splitlines()
        raise ValueError(
            f"{name}: failed on {what}: {type(error).__name__}" + (f": {text[0]}" if text else "")
        ) from None


SCALAR_TIME = jax.ShapeDtypeStruct((), jnp.float64)
