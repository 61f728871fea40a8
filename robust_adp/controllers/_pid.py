import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._base import AbstractRobustController, real_array
from ._joint_errors import check_gain, joint_errors


class PD(AbstractRobustController):
    """Proportional-derivative control of the joint tracking error of an Euler-Lagrange plant.

    `tau = kp e + kd e'`, `e = q_ref - q`, elementwise (a gain is one number for every joint
    or one per joint). No model is used: with gravity, friction or a disturbance the error
    stays bounded, not zero, and shrinks as the gains grow.

    **Arguments:**

    - `kp`: proportional gain (N m / rad).
    - `kd`: derivative gain (N m s / rad).

    Reference: the independent-joint PD law (e.g. Spong, Hutchinson and Vidyasagar, *Robot
    Modeling and Control*, Wiley 2006, "PD control revisited"); a baseline for the RISE and
    actor-critic laws of the thesis's (3.29).
    """

    kp: Float[Array, " n"] = eqx.field(converter=real_array)
    kd: Float[Array, " n"] = eqx.field(converter=real_array)

    def __check_init__(self):
        check_gain("kp", self.kp)
        check_gain("kd", self.kd)

    def initial_state(self, inputs0):
        return None

    def control(self, t, inputs, state):
        e, de = joint_errors("PD", inputs, {"kp": self.kp, "kd": self.kd})
        return self.kp * e + self.kd * de, None


class PIDState(eqx.Module):
    """The integral of the joint tracking error, `int_0^t e`."""

    error_integral: Array


class PID(AbstractRobustController):
    """Proportional-integral-derivative control of the joint tracking error.

    `tau = kp e + ki int_0^t e + kd e'`, `e = q_ref - q`, elementwise. The integral is the
    controller's state (part of the ODE state, zero at the start), like RISE's `rho`. The
    integral term removes a constant offset (gravity at rest); against a moving reference
    and a disturbance the error stays bounded.

    **Arguments:**

    - `kp`: proportional gain (N m / rad).
    - `ki`: integral gain (N m / (rad s)); 0 gives PD with an unused integral.
    - `kd`: derivative gain (N m s / rad).

    Reference: the PID law for manipulators (e.g. Kelly, Santibanez and Loria, *Control of
    Robot Manipulators in Joint Space*, Springer 2005, "PID control").
    """

    kp: Float[Array, " n"] = eqx.field(converter=real_array)
    ki: Float[Array, " n"] = eqx.field(converter=real_array)
    kd: Float[Array, " n"] = eqx.field(converter=real_array)

    def __check_init__(self):
        check_gain("kp", self.kp)
        check_gain("ki", self.ki, allow_zero=True)
        check_gain("kd", self.kd)

    def _errors(self, inputs):
        return joint_errors("PID", inputs, {"kp": self.kp, "ki": self.ki, "kd": self.kd})

    def initial_state(self, inputs0):
        e, _ = self._errors(inputs0)
        return PIDState(error_integral=jnp.zeros_like(e))

    def control(self, t, inputs, state):
        e, de = self._errors(inputs)
        term = self.kp * e + self.ki * state.error_integral + self.kd * de
        return term, PIDState(error_integral=e)
