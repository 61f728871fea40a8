import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, Float

from .. import _checks
from ..plants import AbstractPlant
from ._base import AbstractRobustController, real_array
from ._riccati import solve_continuous_are


class LQR(AbstractRobustController):
    """Linear-quadratic regulator about an equilibrium `(x_eq, u_eq)` of the loop's model.

    `u = u_eq - K (x - x_eq)`, `K = R^-1 B' P`, with `P` the stabilising solution of the
    continuous-time algebraic Riccati equation `A'P + P A - P B R^-1 B' P + Q = 0`, so that
    `K` minimises `int (x - x_eq)' Q (x - x_eq) + (u - u_eq)' R (u - u_eq) dt` for the
    linearisation `A = dF/dx`, `B = dF/du` at `(x_eq, u_eq)` of the model's
    `F(x, u) = x'` (no disturbance). For a control-affine model `F = f(x) + g(x) u` that is
    `A = f'(x_eq) + d/dx (g(x) u_eq)`, `B = g(x_eq)`. The Jacobians are taken by forward-mode
    autodiff and the Riccati equation is solved by Newton-Kleinman iteration
    (`solve_continuous_are`) inside the vector field, so `vmap`, sweeps and gradients over
    `Q`, `R`, `x_eq`, `u_eq` and the model's parameters all see the gain.

    `x` is the plant state flattened in the order of its fields (`[q, q']` for an
    Euler-Lagrange plant, `[eta, nu]` for the vessel); `(x_eq, u_eq)` should be an
    equilibrium, `F(x_eq, u_eq) = 0` (for an arm at rest at `q_eq`, `u_eq = G(q_eq)`), and
    `(A, B)` controllable.

    **Arguments:**

    - `Q`: state weight `(n, n)`, symmetric positive semi-definite.
    - `R`: input weight `(m, m)`, symmetric positive definite.
    - `x_eq`: the equilibrium state, flattened, `(n,)`.
    - `u_eq`: the equilibrium input `(m,)`.

    Thesis: the linear-quadratic instance of the infinite-horizon regulation problem
    (2.18)-(2.20) that the actor-critic learns online, here solved exactly for the
    linearisation.
    """

    Q: Float[Array, "n n"] = eqx.field(converter=real_array)
    R: Float[Array, "m m"] = eqx.field(converter=real_array)
    x_eq: Float[Array, " n"] = eqx.field(converter=real_array)
    u_eq: Float[Array, " m"] = eqx.field(converter=real_array)

    def __check_init__(self):
        _checks.square("Q", self.Q)
        _checks.finite("Q", self.Q)
        q = _checks.concrete(self.Q)
        if q is not None:
            scale = max(1.0, float(np.abs(q).max()))
            if not np.allclose(q, q.T, rtol=0, atol=1e-12 * scale):
                raise ValueError("Q: must be symmetric")
            smallest = np.linalg.eigvalsh(q)[0]
            if smallest < -1e-12 * scale:
                raise ValueError(
                    f"Q: must be positive semi-definite (smallest eigenvalue {smallest:.3g})"
                )
        _checks.symmetric_positive_definite("R", self.R)
        n, m = jnp.shape(self.Q)[0], jnp.shape(self.R)[0]
        _checks.shape("x_eq", self.x_eq, (n,), " (one entry per row of Q)")
        _checks.finite("x_eq", self.x_eq)
        _checks.shape("u_eq", self.u_eq, (m,), " (one entry per row of R)")
        _checks.finite("u_eq", self.u_eq)

    def _dynamics(self, model: AbstractPlant, plant_state):
        """`F(x, u)` on the flattened state, and the flattening of the plant state."""
        flat, unravel = ravel_pytree(plant_state)
        if flat.shape != self.x_eq.shape:
            raise ValueError(
                f"x_eq: has {self.x_eq.shape[0]} entries, the plant state has {flat.shape[0]}"
            )

        def dynamics(x, u):
            rate = model.vector_field(unravel(x), u, jnp.zeros_like(u))
            return ravel_pytree(rate)[0]

        return dynamics, flat

    def linearisation(self, model: AbstractPlant, plant_state) -> tuple[Array, Array]:
        """`(A, B)` at `(x_eq, u_eq)`; `plant_state` gives the state's structure (any value)."""
        dynamics, _ = self._dynamics(model, plant_state)
        return jax.jacfwd(dynamics, argnums=(0, 1))(self.x_eq, self.u_eq)

    def gain(self, model: AbstractPlant, plant_state) -> Array:
        """`K = R^-1 B' P`, shape `(m, n)`."""
        a, b = self.linearisation(model, plant_state)
        p = solve_continuous_are(a, b, self.Q, self.R)
        return jnp.linalg.solve(self.R, b.T @ p)

    def initial_state(self, inputs0):
        return None

    def control(self, t, inputs, state):
        _, x = self._dynamics(inputs.model, inputs.plant_state)
        gain = self.gain(inputs.model, inputs.plant_state)
        return self.u_eq - gain @ (x - self.x_eq), None
