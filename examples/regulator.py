"""A nonlinear regulator whose optimal value function is known in closed form.

The system, with one input,

    x1' = x2
    x2' = -x2 + 1/2 x1^2 (x1 + x2) + sqrt(1 + x1^2) u,

and the cost `int x'x + u^2 dt` (`Q = I`, `R = 1`) have the optimal value

    V*(x) = 2 x1^2 + 2 x1 x2 + x2^2 = x' P x,   P = [[2, 1], [1, 1]],

and the optimal feedback `u* = -1/2 R^-1 g(x)' dV*/dx' = -sqrt(1 + x1^2) (x1 + x2)`. On the
quadratic basis `[x1^2, x1 x2, x2^2]` the ideal weights are `W = [2, 2, 1]`.

Derivation (the converse-HJB construction: choose `V*` and `g`, then solve the HJB for `f`).
For `x' = f(x) + g(x) u` and this cost, the HJB equation is

    0 = x'x + dV*/dx f(x) - 1/4 dV*/dx g(x) g(x)' dV*/dx'.

Take `V* = x' P x` (so `dV*/dx' = 2 P x`), `f1 = x2`, `g = [0, gamma(x)]'`. With
`P = [[a, b], [b, c]]` the equation reads

    0 = x1^2 + x2^2 + 2 (a x1 + b x2) x2 + 2 (b x1 + c x2) f2 - (b x1 + c x2)^2 gamma^2,

which gives a smooth `f2` only if `(b x1 + c x2)` divides `x1^2 + 2 a x1 x2 + (1 + 2 b) x2^2`.
With `b = c = 1` that quadratic must be `(x1 + x2)(x1 + 3 x2)`, so `a = 2`, and

    f2 = 1/2 (x1 + x2) gamma^2 - 1/2 (x1 + 3 x2).

Choosing `gamma = sqrt(1 + x1^2)` makes `gamma^2 = 1 + x1^2` and `f2 = -x2 + 1/2 x1^2 (x1 +
x2)`. Check: `2 x'P f = 2 x1 x2 + x1^2 (x1 + x2)^2` and `(g'P x)^2 = (1 + x1^2)(x1 + x2)^2`,
so the HJB residual is `x1^2 + x2^2 + 2 x1 x2 - (x1 + x2)^2 = 0`. `P` is positive definite
(`det P = 1`) and `dV*/dt = -x'x - u*^2` along the optimal loop, so `V*` is a Lyapunov
function: `u*` regulates from every initial state.

The linearisation at the origin is `A = [[0, 1], [0, -1]]`, `B = [0, 1]'` (`gamma(0) = 1`),
whose Riccati solution is the same `P`: the LQR gain is `K = B'P = [1, 1]`, `u = -(x1 +
x2)`, with the closed-loop matrix `A - B K = [[0, 1], [-1, -2]]` (eigenvalues -1, -1). Away
from the origin the LQR law is not optimal: it lacks the factor `sqrt(1 + x1^2)`, and the
term `1/2 x1^3` of `f2` outgrows it, so its region of attraction is bounded.

`examples/regulator.toml` learns `V*` online with the actor-critic and
`examples/regulator_lqr.toml` runs the LQR baseline; `robust-adp compare` puts them side by
side. `python examples/regulator.py` builds both from Python with `radp.regulator`.
"""

import jax.numpy as jnp
import numpy as np

# V* = x' P x on the basis [x1^2, x1 x2, x2^2].
IDEAL_WEIGHTS = np.array([2.0, 2.0, 1.0])
P = np.array([[2.0, 1.0], [1.0, 1.0]])


def drift(x):
    """`f(x) = [x2, -x2 + 1/2 x1^2 (x1 + x2)]`."""
    x1, x2 = x
    return jnp.array([x2, -x2 + 0.5 * x1**2 * (x1 + x2)])


def input_matrix(x):
    """`g(x) = [0, sqrt(1 + x1^2)]'`, shape `(2, 1)`."""
    return jnp.array([[0.0], [jnp.sqrt(1.0 + x[0] ** 2)]])


def optimal_value(x):
    """`V*(x) = x' P x`."""
    return x @ jnp.asarray(P) @ x


def optimal_control(x):
    """`u*(x) = -sqrt(1 + x1^2) (x1 + x2)`, shape `(1,)`."""
    return -(input_matrix(x).T @ (jnp.asarray(P) @ x))


def learner(kc: float = 10.0):
    """The actor-critic of regulator.toml on the basis [x1^2, x1 x2, x2^2], critic gain `kc`."""
    from robust_adp import learning

    return learning.ActorCritic(
        basis=learning.QuadraticBasis(2),
        Q=jnp.eye(2),
        R=jnp.eye(1),
        kc=kc,
        normaliser=1.0,
        ka1=1.0,
        ka2=2.0,
        actor_factor=0.5,
        cost_weight=1.0,
        critic_weights0=jnp.ones(3),
        actor_weights0=jnp.ones(3),
        covariance0=100 * jnp.eye(3),
    )


def main(t1: float = 30.0) -> None:
    """Learn the regulator and run its LQR baseline from Python (the loops of
    regulator.toml and regulator_lqr.toml), and print both."""
    import diffrax as dfx
    import equinox as eqx
    import jax

    import robust_adp as radp
    from robust_adp import controllers, learning, metrics, probing

    jax.config.update("jax_enable_x64", True)
    x0 = [1.0, 1.0]
    exploration = probing.SumOfSinusoidsProbing(
        amplitude=[[2.0, 2.0, 2.0, 2.0]], frequency=[[0.5, 1.3, 2.7, 4.1]], t_off=2 / 3 * t1
    )
    learned = radp.regulator(drift, input_matrix, learner(), x0, probing=exploration)
    lqr = radp.regulator(
        drift,
        input_matrix,
        learning.NoLearner(),
        x0,
        controller=controllers.LQR(Q=jnp.eye(2), R=jnp.eye(1), x_eq=[0.0, 0.0], u_eq=[0.0]),
    )
    solve = eqx.filter_jit(radp.simulate)
    step = dfx.PIDController(rtol=1e-8, atol=1e-8)
    for name, loop in (("learned", learned), ("lqr", lqr)):
        traj = solve(loop, t1, stepsize_controller=step)
        line = (
            f"{name:8} ok {bool(traj.ok)}  RMSE {float(metrics.rmse(traj.tracking_error)):.4g}  "
            f"E_T {float(metrics.energy(traj.plant_input)):.4g}"
        )
        if traj.final_state.learner is not None:
            weights = np.asarray(traj.final_state.learner.critic_weights)
            error = float(metrics.weight_error(weights, IDEAL_WEIGHTS))
            line += f"  critic {np.array2string(weights, precision=4)}  |W - W*| {error:.2g}"
        print(line)
    gain = lqr.controller.gain(lqr.model, lqr.initial)
    print("LQR gain", np.asarray(gain), "(B'P = [[1, 1]])")


if __name__ == "__main__":
    main()
