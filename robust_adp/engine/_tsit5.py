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


class UnrolledTsit5(dfx.AbstractERK):
    """Tsitouras' 5(4) method (diffrax's `Tsit5` tableau and interpolation) with its seven
    stages written out in straight-line code.

    `dfx.Tsit5` runs its stages in an inner loop (one stage per iteration, the tableau indexed
    dynamically, every stage buffer multiplied by a full tableau row); under `vmap` on CPU that
    loop, not the vector field, dominates the cost of a step (docs/performance.md).
    Unrolled, XLA sees one straight block per step. Same steps and results as `dfx.Tsit5` to
    rounding (tested).

    The stages run inside a one-iteration checkpointed loop, as diffrax's run theirs, so
    that reverse mode recomputes each step bit for bit (see `step`); written inline, they
    gave wrong reverse-mode gradients through the arm loop. Sweeps use it in place of `tsit5`
    (batched, it is faster per step but slower to compile, so single runs keep `dfx.Tsit5`;
    benchmarks/RESULTS.md).
    """

    # An AbstractERK only so that diffrax's ForwardMode, which switches the stage loop of its
    # RK solvers to a plain `lax` loop (`scan_kind`), does so here too; `step` is our own.
    tableau: ClassVar = _TABLEAU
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
        evaluate_f0 = eqxi.unvmap_any(first_step | made_jump)

        def stages():
            f0 = jax.lax.cond(evaluate_f0, lambda: terms.vf(t0, y0, args), lambda: f_last)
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
            return y1, y_error, k, f

        # The stages run as the body of a one-iteration checkpointed loop, as diffrax's own
        # RK solvers run theirs: reverse mode (RecursiveCheckpointAdjoint) re-evaluates every
        # step on the backward pass and recomputes accept/reject and the next step size from
        # that re-evaluation. Inlined, the step is re-evaluated as part of the linearised
        # body, which XLA compiles differently (different rounding: most re-evaluated steps
        # are not bitwise equal to the forward pass's); at tight tolerances the
        # error estimate is rounding-dominated, so steps accepted in the forward pass were
        # rejected on the backward pass and the reverse gradient went through the wrong
        # branch. Behind the loop's custom VJP, the primal is the same computation forwards
        # and backwards.
        if self.scan_kind == "lax":
            # Forward mode (`dfx.ForwardMode`, `simulate`'s plain loops) recomputes nothing.
            y1, y_error, k, f = stages()
            dense_info = dict(y0=y0, y1=y1, k=k)
            return y1, y_error, dense_info, (jnp.array(False), f), dfx.RESULTS.successful
        out_struct = jax.eval_shape(stages)
        init = (jnp.array(0), jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), out_struct))
        _, (y1, y_error, k, f) = eqxi.while_loop(
            lambda carry: carry[0] < 1,
            lambda carry: (carry[0] + 1, stages()),
            init,
            max_steps=1,
            kind="checkpointed" if self.scan_kind is None else self.scan_kind,
            checkpoints=1,
        )
        dense_info = dict(y0=y0, y1=y1, k=k)
        return y1, y_error, dense_info, (jnp.array(False), f), dfx.RESULTS.successful

    def func(self, terms, t0, y0, args):
        return terms.vf(t0, y0, args)
