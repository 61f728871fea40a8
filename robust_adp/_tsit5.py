from collections.abc import Callable
from typing import ClassVar

import diffrax as dfx
import equinox.internal as eqxi
import jax
import jax.numpy as jnp

_TABLEAU = dfx.Tsit5.tableau


def _combine(y0, ks, coefficients):
    """`y0 + sum_j c_j k_j` leaf by leaf, skipping zero coefficients."""
    terms = [(float(c), k) for c, k in zip(coefficients, ks, strict=False) if c != 0]

    def leaf(y, *k_leaves):
        out = y
        for (c, _), k in zip(terms, k_leaves, strict=True):
            out = out + c * k
        return out

    return jax.tree.map(leaf, y0, *[k for _, k in terms])


class UnrolledTsit5(dfx.AbstractAdaptiveSolver):
    """Tsitouras' 5(4) method (diffrax's `Tsit5` tableau and interpolation) with its seven
    stages written out in straight-line code.

    `dfx.Tsit5` runs its stages in an inner loop (one stage per iteration, the tableau indexed
    dynamically, every stage buffer multiplied by a full tableau row); under `vmap` on CPU that
    loop, not the vector field, dominated the cost of a step (measured: README, Performance).
    Unrolled, XLA sees one straight block per step. Same steps and results as `dfx.Tsit5` to
    rounding (tested).

    For plain runs and forward-mode derivatives only: its reverse-mode gradients through the
    arm loop disagree with central differences by percents (forward mode and `dfx.Tsit5`
    agree to 1e-6), and the cause is not found. Sweeps use it in place of `tsit5` (batched, it
    is 1.74x faster per step; it compiles in twice the time, so single runs keep `dfx.Tsit5`).
    """

    term_structure: ClassVar = dfx.AbstractTerm
    interpolation_cls: ClassVar[Callable[..., dfx.AbstractLocalInterpolation]] = (
        dfx.Tsit5.interpolation_cls
    )

    def order(self, terms):
        return 5

    def error_order(self, terms):
        return dfx.Tsit5().error_order(terms)

    def init(self, terms, t0, t1, y0, args):
        # As diffrax's FSAL solvers: the first derivative is evaluated inside the first step.
        return jnp.array(True), jax.tree.map(jnp.zeros_like, y0)

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        first_step, f_last = solver_state
        # On the first step and after a jump in the vector field (the probing switch-off) the
        # first-same-as-last derivative is missing or stale; evaluate it (once for the whole
        # batch, as diffrax does).
        f0 = jax.lax.cond(
            eqxi.unvmap_any(first_step | made_jump),
            lambda: terms.vf(t0, y0, args),
            lambda: f_last,
        )
        control = terms.contr(t0, t1)
        dt = t1 - t0
        ks = [terms.prod(f0, control)]
        for c, a in zip(_TABLEAU.c, _TABLEAU.a_lower, strict=True):
            y_stage = _combine(y0, ks, a)
            f = terms.vf(t0 + float(c) * dt, y_stage, args)
            ks.append(terms.prod(f, control))
        # First same as last: the last stage is evaluated at (t1, y1).
        y1 = y_stage
        y_error = _combine(jax.tree.map(jnp.zeros_like, y0), ks, _TABLEAU.b_error)
        k = jax.tree.map(lambda *leaves: jnp.stack(leaves), *ks)
        dense_info = dict(y0=y0, y1=y1, k=k)
        return y1, y_error, dense_info, (jnp.array(False), f), dfx.RESULTS.successful

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)
