from collections.abc import Callable

import jax
import jax.numpy as jnp

from ._closed_loop import ClosedLoop
from ._custom_types import Array
from .controllers import AbstractRobustController, NoRobustControl
from .disturbances import ZeroDisturbance
from .error_systems import RegulationErrorSystem
from .learning import AbstractLearner
from .observers import NoObserver
from .plants import ControlAffineSystem
from .probing import AbstractProbingSignal, NoProbing
from .references import LinearExosystem


def regulator(
    drift: Callable[[Array], Array],
    input_matrix: Callable[[Array], Array],
    learner: AbstractLearner,
    x0: Array,
    *,
    probing: AbstractProbingSignal | None = None,
    controller: AbstractRobustController | None = None,
) -> ClosedLoop:
    """An online optimal regulator for a user's system `x' = f(x) + g(x) u`.

    The learner (usually `learning.ActorCritic` with the user's basis, `Q`, `R` and gains)
    drives `x` to the origin while it learns the value function; `probing` adds exploration.
    A `controller` adds its input to the learner's: `controllers.LQR(Q, R, x_eq, u_eq)` with
    `learning.NoLearner()` is the linear-quadratic regulator of the linearisation, in one call.

    **Arguments:**

    - `drift`: `f(x)`, a plain JAX function.
    - `input_matrix`: `g(x)`, a plain JAX function returning `(n, m)`.
    - `learner`: the online learner.
    - `x0`: the initial state.
    - `probing`: an exploration signal of dimension `m` (default none).
    - `controller`: a controller acting on the input channel, such as `controllers.LQR`
      (default none).

    Thesis: Section 2.1.3, eq. (2.18)-(2.20).
    """
    x0 = jnp.asarray(x0, dtype=float)
    system = ControlAffineSystem(drift, input_matrix, x0.shape[0])
    m = jax.eval_shape(input_matrix, x0).shape[1]
    return ClosedLoop(
        plant=system,
        model=system,
        reference=LinearExosystem(jnp.zeros((0, 0)), jnp.zeros(0), jnp.zeros(0)),
        disturbance=ZeroDisturbance(m),
        error_system=RegulationErrorSystem(),
        controller=NoRobustControl() if controller is None else controller,
        learner=learner,
        observer=NoObserver(),
        probing=NoProbing(m) if probing is None else probing,
        initial=x0,
    )
