"""The continuous-time algebraic Riccati equation, solved by Newton-Kleinman iteration in
traceable JAX (jit, vmap, forward and reverse mode), for the small systems a controller
linearises."""

import jax
import jax.lax as lax
import jax.numpy as jnp

from .._custom_types import Array

# Newton-Kleinman converges quadratically once near the solution, monotonically before;
# this cap is far above the iterations any well-posed problem here needs (about 10).
_MAX_ITERATIONS = 100


def solve_lyapunov(a: Array, w: Array) -> Array:
    """`X` with `a' X + X a + w = 0`, symmetrised (for a symmetric `w`: the solution itself).

    Written as the Kronecker system `(a' (x) I + I (x) a') vec(X) = -vec(w)` of `n^2`
    unknowns, solved directly: exact to rounding, differentiable and batchable, and meant
    for small `n` (its cost grows as `n^6`). `a` must have no two eigenvalues summing to
    zero (a Hurwitz `a` has none).
    """
    n = a.shape[0]
    eye = jnp.eye(n, dtype=a.dtype)
    operator = jnp.kron(a.T, eye) + jnp.kron(eye, a.T)
    x = jnp.linalg.solve(operator, -jnp.reshape(w, (n * n,))).reshape(n, n)
    return (x + x.T) / 2


def stabilising_gain(a: Array, b: Array) -> Array:
    """A gain `K` with `a - b K` Hurwitz, for a controllable pair `(a, b)`.

    Bass's method: with `beta = ||a||_F + 1` (so `-(a + beta I)` is Hurwitz), `Z > 0` solves
    `(a + beta I) Z + Z (a + beta I)' = 2 b b'`, and `K = b' Z^-1` puts every eigenvalue of
    `a - b K` on `Re = -beta`.

    Reference: Armstrong, "An extension of Bass' algorithm for stabilizing linear continuous
    constant systems", IEEE Trans. Automatic Control 20(1), 1975.
    """
    n = a.shape[0]
    beta = jnp.linalg.norm(a) + 1.0
    shifted = a + beta * jnp.eye(n, dtype=a.dtype)
    z = solve_lyapunov(shifted.T, -2.0 * b @ b.T)
    return jnp.linalg.solve(z, b).T


@jax.custom_jvp
def solve_continuous_are(a: Array, b: Array, q: Array, r: Array) -> Array:
    """The stabilising solution `P` of `a'P + P a - P b r^-1 b' P + q = 0`.

    Newton-Kleinman iteration: from a stabilising `K_0` (`stabilising_gain`), solve the
    Lyapunov equation `(a - b K_i)' P_i + P_i (a - b K_i) + q + K_i' r K_i = 0` and set
    `K_(i+1) = r^-1 b' P_i`, until `P` changes by less than `eps^(3/4)` relative (quadratic
    convergence then puts it at rounding level). `q` is used through its symmetric part;
    `(a, b)` must be controllable, `q >= 0` with `(q, a)` detectable, `r > 0`.

    The derivative is the implicit one: differentiating the equation gives the Lyapunov
    equation `A_c' dP + dP A_c + da' P + P da + dq - P dS P = 0`, `A_c = a - b r^-1 b' P`,
    `dS = d(b r^-1 b')`, so forward and reverse mode cost one more Lyapunov solve each and
    do not differentiate through the iteration.

    Reference: Kleinman, "On an iterative technique for Riccati equation computations",
    IEEE Trans. Automatic Control 13(1), 1968. Matches `scipy.linalg.solve_continuous_are`.
    """
    tolerance = jnp.finfo(a.dtype).eps ** 0.75

    def lyapunov_step(gain):
        return solve_lyapunov(a - b @ gain, q + gain.T @ r @ gain)

    def improve(carry):
        iteration, p, _ = carry
        p_next = lyapunov_step(jnp.linalg.solve(r, b.T @ p))
        change = jnp.linalg.norm(p_next - p) / jnp.linalg.norm(p_next)
        return iteration + 1, p_next, change

    def not_converged(carry):
        iteration, _, change = carry
        # A NaN change stops the iteration: the NaN solution is what the caller reports.
        return (iteration < _MAX_ITERATIONS) & (change > tolerance)

    p0 = lyapunov_step(stabilising_gain(a, b))
    _, p, _ = lax.while_loop(not_converged, improve, (0, p0, jnp.asarray(jnp.inf, a.dtype)))
    return p


@solve_continuous_are.defjvp
def _solve_continuous_are_jvp(primals, tangents):
    a, b, q, r = primals
    da, db, dq, dr = tangents
    p = solve_continuous_are(a, b, q, r)
    r_inv_bt = jnp.linalg.solve(r, b.T)
    closed = a - b @ r_inv_bt @ p
    b_r_inv = jnp.linalg.solve(r.T, b.T).T
    d_input = db @ r_inv_bt + b_r_inv @ db.T - b_r_inv @ dr @ r_inv_bt
    w = da.T @ p + p @ da + dq - p @ d_input @ p
    return p, solve_lyapunov(closed, w)
