"""Shared by the components built from a user's plain JAX functions: their parameters and the
abstract evaluation that checks a function before it is traced into a solve."""

from collections.abc import Callable, Iterator, Mapping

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


class ReadParameters(Mapping):
    """A component's parameters, recording which of them its functions read: passed in place
    of `parameters` to the abstract evaluations that check the functions."""

    def __init__(self, parameters: dict[str, Array]):
        self._parameters, self.read = parameters, set()

    def __getitem__(self, name):
        value = self._parameters[name]
        self.read.add(name)
        return value

    def __iter__(self) -> Iterator[str]:
        self.read.update(self._parameters)  # iterated over: taken as all read
        return iter(self._parameters)

    def __len__(self) -> int:
        return len(self._parameters)

    def refuse_unread(self, functions: str) -> None:
        """A parameter none of the `functions` read is a `ValueError` (a misspelt name
        would otherwise do nothing, silently)."""
        unread = [name for name in self._parameters if name not in self.read]
        if unread:
            raise ValueError(
                f"parameters: {unread[0]!r} is read by none of {functions} "
                f"(they read: {', '.join(sorted(self.read)) or 'none'})"
            )


SCALAR_TIME = jax.ShapeDtypeStruct((), jnp.float64)
