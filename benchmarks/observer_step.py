"""Steps of the vessel with the observer when the observer's linear error dynamics are
stepped exactly or implicitly, against Tsit5, at equal accuracy of the final weights.

    python benchmarks/observer_step.py [--quick] [--jsonl results.jsonl]

The thesis loop (`configs/vessel_ndo.toml`, one variant) over `t1` (5 s; 1 s with
`--quick`; no covariance reset falls in either), through the forward-mode integration loop
(`robust_adp/engine/_integrate.py`) on the flattened state, no samples. In the observer's own
variable `y` the fast modes (the poles of `H = 390 diag(5, 3, 2)`) are spread over the
plant's velocities, its pose error and `y` (the Jacobian's off-diagonal entries reach
3e5), so no diagonal of the state carries them. In the estimate's coordinates,
`z = Delta_hat = y + P(X)`, they are exactly `z' = -H z + dP/dX (X' - G_u u - F)` (the
derivative of `P` along the true motion, a JVP of the error system): constant, linear and
diagonal. Three steps are compared:

- `tsit5`: the shipped solver, in `y`.
- `lawson`: Tsit5 in integrating-factor form, `exp(-c h H)` exact on `z`. The forcing
  `H Delta` on the fast entries costs it its order (order reduction of Lawson methods), so it
  is shown at one tolerance only.
- `imex`: KenCarp4's additive tableau (diffrax's `KenCarp4.tableau`) with `-H z` in the
  implicit part: each implicit stage an elementwise division, no Newton iteration.

The error is the relative max-norm error of the final critic and actor weights against
Tsit5 at 1e-11 in `y`. Step counts are the measurement; the wall times are of prototypes
(no dense output, so no samples and no events) on one thread.
"""

import time

import numpy as np
from _common import CONFIGS, Reporter, parser, setup_jax

jax = setup_jax()

import diffrax as dfx  # noqa: E402
import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
from jax.flatten_util import ravel_pytree  # noqa: E402

from robust_adp.app.config import load_config  # noqa: E402
from robust_adp.engine._integrate import integrate  # noqa: E402
from robust_adp.engine._tsit5 import UnrolledTsit5  # noqa: E402


class _NoDenseOutput(eqx.Module):
    t0: jax.Array
    t1: jax.Array

    def evaluate(self, t0, t1=None, left=True):
        raise NotImplementedError("no dense output: no samples, no events")


class _DiagonalSplit(eqx.Module):
    """A one-step method for `x' = a x + N(t, x)` with `a` diagonal (`rates`), from the
    tableau's stages: `imex` (KenCarp4) or `lawson` (Tsit5)."""

    rates: jax.Array
    kind: str = eqx.field(static=True)
    interpolation_cls = _NoDenseOutput

    def error_order(self, terms):
        return 4 if self.kind == "imex" else 5

    def order(self, terms):
        return self.error_order(terms)

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)

    def init(self, terms, t0, t1, y0, args):
        return None

    def step(self, terms, t0, t1, y0, args, state, made_jump):
        h, a = t1 - t0, self.rates
        if self.kind == "imex":
            explicit, implicit = dfx.KenCarp4.tableau.tableaus
            c = [0.0, *map(float, explicit.c)]
            gamma = float(implicit.a_diagonal[1])
            ns, ls, xs = [], [], [y0]
            for i in range(len(c)):
                if i > 0:
                    rhs = y0
                    for j in range(i):
                        e, m = float(explicit.a_lower[i - 1][j]), float(implicit.a_lower[i - 1][j])
                        rhs = rhs + h * (e * ns[j] + m * ls[j])
                    xs.append(rhs / (1 - h * gamma * a))
                x = xs[i]
                ns.append(terms.vf(t0 + c[i] * h, x, args) - a * x)
                ls.append(a * x)
            slopes = [n + m for n, m in zip(ns, ls, strict=True)]
            y1 = y0 + h * sum(float(b) * s for b, s in zip(explicit.b_sol, slopes, strict=True))
            error = h * sum(float(b) * s for b, s in zip(explicit.b_error, slopes, strict=True))
            return y1, error, {}, None, dfx.RESULTS.successful
        tableau = dfx.Tsit5.tableau
        c = [0.0, *map(float, tableau.c)]
        ns = [terms.vf(t0, y0, args) - a * y0]
        for i in range(1, len(c)):
            x = jnp.exp(c[i] * h * a) * y0
            for j, w in enumerate(tableau.a_lower[i - 1]):
                x = x + h * float(w) * jnp.exp((c[i] - c[j]) * h * a) * ns[j]
            ns.append(terms.vf(t0 + c[i] * h, x, args) - a * x)
        error = sum(
            h * float(w) * jnp.exp((1 - c[j]) * h * a) * ns[j]
            for j, w in enumerate(tableau.b_error)
        )
        return x, error, {}, None, dfx.RESULTS.successful


def main():
    args = parser(__doc__.splitlines()[0]).parse_args()
    report = Reporter("observer_step", args)
    t1 = 1.0 if args.quick else 5.0
    loop = load_config(CONFIGS / "vessel_ndo.toml", [f"sim.t1={t1}"]).loop
    state0 = loop.init()
    flat0, unravel = ravel_pytree(state0)

    def ravel(tree):
        return ravel_pytree(tree)[0]

    def errors(state):
        return loop.error_system(loop.model, state.plant, loop.reference, state.reference)

    def from_estimate(v):
        """The loop's state from the flat state holding `Delta_hat` in the observer's place."""
        state = unravel(v)
        y = state.observer.y - loop.observer.gain(errors(state).state)
        return eqx.tree_at(lambda s: s.observer.y, state, y)

    def field_y(t, v, args):
        return ravel(loop.vector_field(t, unravel(v)))

    def field_z(t, v, args):
        state = from_estimate(v)
        rate = loop.vector_field(t, state)
        _, x_dot = jax.jvp(
            lambda p, r: loop.error_system(loop.model, p, loop.reference, r).state,
            (state.plant, state.reference),
            (rate.plant, rate.reference),
        )
        z_dot = rate.observer.y + loop.observer.gain.jacobian(errors(state).state) @ x_dot
        return ravel(eqx.tree_at(lambda s: s.observer.y, rate, z_dot))

    estimate0 = loop.observer.estimate(errors(state0), state0.observer)
    z0 = ravel(eqx.tree_at(lambda s: s.observer.y, state0, estimate0))
    h_diag = jnp.diag(loop.observer.gain_matrix(errors(state0)))
    rates = jnp.zeros(flat0.size).at[flat0.size - h_diag.size :].set(-h_diag)

    @eqx.filter_jit
    def solve(field, v0, solver, tol):
        return integrate(
            field,
            v0,
            0.0,
            t1,
            args=None,
            solver=solver,
            controller=dfx.PIDController(rtol=tol, atol=tol),
            dt0=None,
            max_steps=10**6,
            jump_ts=loop.jump_times(),
        )

    def weights(state):
        learner = state.learner
        return np.concatenate([np.ravel(learner.critic_weights), np.ravel(learner.actor_weights)])

    reference = weights(unravel(solve(field_y, flat0, dfx.Tsit5(), 1e-11).final_state))
    cases = [
        ("tsit5", field_y, flat0, UnrolledTsit5(), unravel, (1e-6, 1e-7, 1e-8)),
        ("lawson", field_z, z0, _DiagonalSplit(rates, "lawson"), from_estimate, (1e-6,)),
        ("imex", field_z, z0, _DiagonalSplit(rates, "imex"), from_estimate, (1e-4, 1e-5, 1e-6)),
    ]
    for name, field, v0, solver, state_of, tolerances in cases:
        for tol in tolerances:
            out = jax.block_until_ready(solve(field, v0, solver, tol))
            began = time.perf_counter()
            out = jax.block_until_ready(solve(field, v0, solver, tol))
            wall = time.perf_counter() - began
            w = weights(state_of(out.final_state))
            report.emit(
                {
                    "case": "vessel_ndo",
                    "t1": t1,
                    "method": name,
                    "tol": tol,
                    "weights_error": float(
                        np.max(np.abs(w - reference)) / np.max(np.abs(reference))
                    ),
                    "steps": int(out.num_steps),
                    "accepted": int(out.num_accepted_steps),
                    "s": wall,
                }
            )
    report.table(
        ["method", "tol", "weights_error", "steps", "accepted", "s"],
        f"The vessel with the observer, {t1} s: the observer's linear part stepped exactly",
    )


if __name__ == "__main__":
    main()
