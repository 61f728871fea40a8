import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from .. import _checks
from ._base import AbstractReference, ReferenceSignals


class LinearExosystem(AbstractReference):
    """Affine exosystem `z' = S z + c` whose state is the reference position.

    The arm's `q_ref = [3 sin t, 3 cos t]` is `S = [[0, 1], [-1, 0]]`, `c = 0`, `z(0) = [0, 3]`;
    the vessel's circle (4.26) is `S = [[0, -0.2, 0], [0.2, 0, 0], [0, 0, 0]]`, `c = [0, 0, 0.2]`,
    `z(0) = [0, -12, 0]`. Velocity and acceleration follow exactly: `S z + c`, `S (S z + c)`.

    **Arguments:**

    - `generator`: `S`.
    - `offset`: `c`.
    - `initial`: `z(0)`.

    Thesis: eq. (3.11)-(3.12) (`q_ref' = f_ref(q_ref)`), (4.26) and `h_d`.
    """

    generator: Float[Array, "n n"] = eqx.field(converter=jnp.asarray)
    offset: Float[Array, " n"] = eqx.field(converter=jnp.asarray)
    initial: Float[Array, " n"] = eqx.field(converter=jnp.asarray)

    def __check_init__(self):
        _checks.shape("initial", self.initial, (None,))
        n = jnp.shape(self.initial)[0]
        _checks.shape("generator", self.generator, (n, n), " to match initial")
        _checks.shape("offset", self.offset, (n,), " to match initial")
        for name in ("generator", "offset", "initial"):
            _checks.finite(name, getattr(self, name))

    def init(self):
        return self.initial

    def vector_field(self, state):
        return self.generator @ state + self.offset

    def signals(self, state):
        velocity = self.vector_field(state)
        return ReferenceSignals(
            position=state, velocity=velocity, acceleration=self.generator @ velocity
        )
