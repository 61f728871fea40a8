import abc

import equinox as eqx
import jax.numpy as jnp

from .._custom_types import Array, ScalarLike


class AbstractProbingSignal(eqx.Module):
    """Exploration signal `n(t)` added to the plant input for persistence of excitation."""

    @abc.abstractmethod
    def __call__(self, t: ScalarLike) -> Array:
        """Probing signal at time `t`."""

    @abc.abstractmethod
    def jump_times(self) -> Array:
        """Times at which the signal is discontinuous (declared to adaptive solvers)."""


class NoProbing(AbstractProbingSignal):
    """No probing signal: zeros of length `dim`, or a scalar zero that broadcasts (`dim = None`).

    **Arguments:**

    - `dim`: the number of input channels (None: a scalar zero).
    """

    dim: int | None = eqx.field(static=True, default=None)

    def __call__(self, t):
        return jnp.zeros(() if self.dim is None else self.dim)

    def jump_times(self):
        return jnp.zeros((0,))
