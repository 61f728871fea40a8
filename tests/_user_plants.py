"""Plain JAX functions of user plants, importable by configs as `tests._user_plants:name`."""

import jax.numpy as jnp


def arm_mass_matrix(q, p):
    """The two-link arm's `M(q)` (3.30), written as a user would, from its lumped `zeta`."""
    z1, z2, z3 = p["zeta"][0], p["zeta"][1], p["zeta"][2]
    c2 = jnp.cos(q[1])
    return jnp.array([[z1 + 2 * z2 * c2, z3 + z2 * c2], [z3 + z2 * c2, z3]])


def arm_gravity(q, p):
    z4, z5 = p["zeta"][3], p["zeta"][4]
    return jnp.array([z4 * jnp.cos(q[0]) + z5 * jnp.cos(q[0] + q[1]), z5 * jnp.cos(q[0] + q[1])])


def three_link_mass_matrix(q, p):
    """A planar three-link arm of point masses `m` at the ends of links of lengths `l`:
    `M = sum_k m_k J_k' J_k`, `J_k` the Jacobian of mass k's position."""
    m, length = p["m"], p["l"]
    angles = jnp.cumsum(q)
    # d(x_k, y_k)/dq_j = sum over links i >= j up to k of l_i (-sin, cos)(angle_i)
    mass = jnp.zeros((3, 3))
    for k in range(3):
        jac = jnp.stack(
            [
                jnp.stack(
                    [
                        sum(-length[i] * jnp.sin(angles[i]) for i in range(j, k + 1)),
                        sum(length[i] * jnp.cos(angles[i]) for i in range(j, k + 1)),
                    ]
                )
                if j <= k
                else jnp.zeros(2)
                for j in range(3)
            ],
            axis=1,
        )
        mass = mass + m[k] * jac.T @ jac
    return mass + 1e-2 * jnp.eye(3)  # link inertias about their joints


def circle_reference(t, p):
    """`q_ref = [a sin t, a cos t]`, the arm study's reference, as a function of time."""
    return p["a"] * jnp.array([jnp.sin(t), jnp.cos(t)])


def chirp_reference(t, p):
    return jnp.array([p["a"] * jnp.sin(p["w"] * t), jnp.cos(t**2)])


def cubic_terms(x):
    return jnp.array([x[0] ** 2, x[0] * x[1] ** 2, x[1] ** 3])


def pendulum_mass_matrix(q, p):
    """A pendulum of a point mass `m` on a massless rod of length `l`: `M = m l^2`."""
    return jnp.reshape(p["m"] * p["l"] ** 2, (1, 1))


def pendulum_gravity(q, p):
    """`G = m g l sin q`, `q` measured from the hanging position."""
    return p["m"] * p["g"] * p["l"] * jnp.sin(q)


def viscous_friction(dq, p):
    """`F = b q'`, elementwise."""
    return p["b"] * dq


def three_link_gravity(q, p):
    """`G = dV/dq` for the point masses of `three_link_mass_matrix` under gravity `g` along
    `-y`: `V = g sum_k m_k y_k`, `y_k = sum_{i <= k} l_i sin(angle_i)`, so
    `G_j = g sum_{k >= j} m_k sum_{i = j..k} l_i cos(angle_i)`."""
    m, length, g = p["m"], p["l"], p["g"]
    angles = jnp.cumsum(q)
    return jnp.stack(
        [
            g
            * sum(
                m[k] * sum(length[i] * jnp.cos(angles[i]) for i in range(j, k + 1))
                for k in range(j, 3)
            )
            for j in range(3)
        ]
    )


def sine_reference(t, p):
    """`q_ref = [a sin(w t)]`, a one-joint reference as a function of time."""
    return jnp.reshape(p["a"] * jnp.sin(p["w"] * t), (1,))


def squared_sine_probing(t, p):
    """`n(t) = a [sin^2(t) cos(t), sin(3 t)]`."""
    return p["a"] * jnp.array([jnp.sin(t) ** 2 * jnp.cos(t), jnp.sin(3 * t)])


def cart_pendulum_mass_matrix(q, p):
    """A cart of mass `mc` on a rail (`q[0]`, m) carrying a pendulum, a point mass `mp` on a
    massless rod of length `l` (`q[1]`, rad from hanging): `M = [[mc + mp, mp l cos q1],
    [mp l cos q1, mp l^2]]`, positive definite iff `mp > 0` and `mc + mp sin^2 q1 > 0`."""
    mc, mp, length = p["mc"], p["mp"], p["l"]
    coupling = mp * length * jnp.cos(q[1])
    return jnp.array([[mc + mp, coupling], [coupling, mp * length**2]])


def cart_pendulum_gravity(q, p):
    """`G = [0, mp g l sin q1]`, `g = 9.81`."""
    return jnp.array([0.0 * q[0], p["mp"] * 9.81 * p["l"] * jnp.sin(q[1])])
