"""A planar three-link arm in a vertical plane, from plain functions.

Link `i` is a uniform rod of mass `m_i` and length `l_i` (centre of mass at its middle,
inertia `m_i l_i^2 / 12` about it), joint angles `q_i` relative to the previous link, `q_1`
from the horizontal. With the centre-of-mass positions `p_i(q)` and the absolute angles
`theta_i = q_1 + ... + q_i`,

    M(q) = sum_i m_i Jp_i(q)' Jp_i(q) + (m_i l_i^2 / 12) Jtheta_i' Jtheta_i,
    G(q) = dU/dq',  U(q) = g sum_i m_i y_i(q),
    F(q') = c q'  (viscous friction),

where `Jp_i = dp_i/dq` (forward-mode autodiff) and `Jtheta_i` is the row `[1, .., 1, 0, ..]`
with `i` ones. `C` is left to `EulerLagrangeSystem`, which derives it from `M` by the
Christoffel symbols, so `M' - 2 C` is skew symmetric. The reference is a sum of sinusoids
`q_ref,i(t) = c_i + a_i sin(w_i t + phi_i)` (a `FunctionReference`).

`examples/three_link_arm.toml` names these functions (`plugins = ["three_link_arm.py"]`,
`M = "three_link_arm:mass_matrix"`) and puts the arm under time-varying RISE and the
actor-critic; `python examples/three_link_arm.py` builds the same loop from Python.
"""

import jax
import jax.numpy as jnp

GRAVITY = 9.81
PARAMETERS = {"m": [2.0, 1.5, 1.0], "l": [1.0, 0.8, 0.6], "c": [0.5, 0.5, 0.5]}
REFERENCE = {
    "centre": [0.3, 0.4, 0.2],
    "amplitude": [1.0, 0.8, 0.6],
    "frequency": [1.0, 1.0, 1.0],
    "phase": [0.0, 1.0, 2.0],
}


def centres_of_mass(q, p):
    """`(3, 2)`: the planar position of each link's centre of mass."""
    theta = jnp.cumsum(q)
    ends = p["l"][:, None] * jnp.stack([jnp.cos(theta), jnp.sin(theta)], axis=1)
    joints = jnp.cumsum(ends, axis=0) - ends  # where each link starts
    return joints + 0.5 * ends


def mass_matrix(q, p):
    """`M(q) = sum_i m_i Jp_i' Jp_i + I_i Jtheta_i' Jtheta_i`, shape `(3, 3)`."""
    jp = jax.jacfwd(centres_of_mass)(q, p)  # (link, xy, joint)
    translation = jnp.einsum("i,ixj,ixk->jk", p["m"], jp, jp)
    jtheta = jnp.tril(jnp.ones((3, 3)))  # row i: d theta_i / dq
    inertia = p["m"] * p["l"] ** 2 / 12
    return translation + jtheta.T @ (inertia[:, None] * jtheta)


def potential(q, p):
    """`U(q) = g sum_i m_i y_i(q)`."""
    return GRAVITY * p["m"] @ centres_of_mass(q, p)[:, 1]


def gravity(q, p):
    """`G(q) = dU/dq'`, shape `(3,)`."""
    return jax.grad(potential)(q, p)


def friction(dq, p):
    """`F(q') = c q'`, shape `(3,)`."""
    return p["c"] * dq


def reference(t, p):
    """`q_ref(t) = centre + amplitude sin(frequency t + phase)`, shape `(3,)`."""
    return p["centre"] + p["amplitude"] * jnp.sin(p["frequency"] * t + p["phase"])


def main(t1: float = 20.0) -> None:
    """Build the arm and the loop of three_link_arm.toml in Python, simulate and print."""
    import dataclasses
    from pathlib import Path

    import equinox as eqx

    import robust_adp as radp
    from robust_adp.app.config import load_config

    jax.config.update("jax_enable_x64", True)
    arm = radp.plants.EulerLagrangeSystem(
        3, mass_matrix, G=gravity, F=friction, parameters=PARAMETERS
    )
    study = load_config(Path(__file__).with_name("three_link_arm.toml"), [f"sim.t1={t1}"])
    loop = dataclasses.replace(study.loop, plant=arm, model=arm)
    traj = eqx.filter_jit(radp.simulate)(loop, t1, **study.sim.simulate_options())
    print(
        f"ok {bool(traj.ok)}  RMSE {float(radp.metrics.rmse(traj.tracking_error)):.4g}  "
        f"E_T {float(radp.metrics.energy(traj.plant_input)):.4g}"
    )


if __name__ == "__main__":
    main()
