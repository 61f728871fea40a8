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


# The keys of the abstract checks that passed (`checked_once`).
_PASSED: set = set()


def checked_once(check: Callable[[], None], *key) -> None:
    """Run `check()` (abstract evaluations of a component's functions) unless it passed
    before for an equal `key`: the functions and the shapes and dtypes of the parameters
    (`parameter_shapes`), which are all such a check depends on. A sweep builds the
    component again for every variant (`_variant_checks`) with other values of the same
    shapes; tracing the functions each time took tens of milliseconds per variant."""
    try:
        known = key in _PASSED
    except TypeError:  # an unhashable callable: checked every time
        check()
        return
    if not known:
        check()
        _PASSED.add(key)


def parameter_shapes(parameters: dict[str, Array]) -> tuple:
    """`(name, shape, dtype)` of each parameter, for `checked_once`'s key."""
    return tuple((name, jnp.shape(v), jnp.result_type(v).name) for name, v in parameters.items())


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
