import equinox as eqx
from jaxtyping import Array, Float

from ..plants import AbstractEulerLagrangePlant
from ._base import AbstractRobustController, real_array
from ._joint_errors import check_gain, joint_errors


class ComputedTorque(AbstractRobustController):
    """Computed-torque (inverse-dynamics) control of an Euler-Lagrange plant with a known model.

    `tau = M(q) (q_ref'' + kd e' + kp e) + C(q, q') q' + G(q) + F(q')`, `e = q_ref - q`, with
    `M, C, G, F` those of the loop's `model` (the assumed plant). When the model is the plant
    and there is no disturbance, `M(q) q'' + C q' + G + F = tau` gives
    `e'' + kd e' + kp e = 0` elementwise: each joint's error is that of a linear second-order
    system with natural frequency `sqrt(kp)` and damping ratio `kd / (2 sqrt(kp))`, decaying
    exponentially for positive gains. A model error or disturbance `d` enters as
    `e'' + kd e' + kp e = M^-1 (d + (plant - model) terms)`.

    **Arguments:**

    - `kp`: proportional gain (1/s^2; one number for every joint or one per joint).
    - `kd`: derivative gain (1/s).

    Reference: the inverse-dynamics law (e.g. Spong, Hutchinson and Vidyasagar, *Robot
    Modeling and Control*, Wiley 2006, "Inverse dynamics"), on the plant (3.1); a baseline
    for the thesis's (3.29).
    """

    kp: Float[Array, " n"] = eqx.field(converter=real_array)
    kd: Float[Array, " n"] = eqx.field(converter=real_array)

    def __check_init__(self):
        check_gain("kp", self.kp)
        check_gain("kd", self.kd)

    def initial_state(self, inputs0):
        return None

    def control(self, t, inputs, state):
        e, de = joint_errors("ComputedTorque", inputs, {"kp": self.kp, "kd": self.kd})
        model = inputs.model
        if not isinstance(model, AbstractEulerLagrangePlant):
            raise ValueError(
                "ComputedTorque needs an Euler-Lagrange model (M, C, G, F), got "
                f"{type(model).__name__}"
            )
        q, dq = inputs.plant_state.q, inputs.plant_state.dq
        acceleration = inputs.reference.acceleration + self.kd * de + self.kp * e
        torque = (
            model.mass_matrix(q) @ acceleration
            + model.coriolis_matrix(q, dq) @ dq
            + model.gravity(q)
            + model.friction(dq)
        )
        return torque, None
