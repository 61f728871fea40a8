"""Whether the small matrix products of the batched vector fields cost: the arm's and the
vessel's vector field per lane (batch 128), with XLA's `dot_general` as JAX lowers it and with
every `dot_general` whose contraction has at most `--max-contraction` entries lowered as a
broadcast multiply and a sum instead (fusible elementwise arithmetic; a CPU lowering rule
registered in this process only, never in the package).

    python benchmarks/dot_lowering.py [--quick] [--max-contraction 16] [--jsonl results.jsonl]

Each mode runs in a fresh process (the lowering rule is process-wide), three measurements
each; the table gives the instructions of the compiled entry computation by kind (`dot`s,
gathers, transposes, copies, fusions) and the time per lane.
"""

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

from _common import CONFIGS, Reporter, parser

# The compiled entry computation's instructions counted by opcode: small products, index
# gathers and layout changes are what would keep XLA from fusing the field's arithmetic.
ENTRY_OPS = {
    "dot": "entry_dots",
    "gather": "entry_gathers",
    "transpose": "entry_transposes",
    "copy": "entry_copies",
    "fusion": "entry_fusions",
}


def measure(max_contraction: int, quick: bool) -> list[dict]:
    """In this process: register the lowering when `max_contraction` > 0, then measure."""
    from _common import setup_jax

    jax = setup_jax()
    import equinox as eqx
    import jax.numpy as jnp
    import numpy as np
    from jax import lax
    from jax.interpreters import mlir
    from step_cost import per_evaluation

    from robust_adp.app.config import load_config

    if max_contraction > 0:
        default = mlir._platform_specific_lowerings["cpu"][lax.dot_general_p].rule

        def as_sum(lhs, rhs, *, dimension_numbers, **_):
            (lc, rc), (lb, rb) = dimension_numbers
            lf = [d for d in range(lhs.ndim) if d not in lc and d not in lb]
            rf = [d for d in range(rhs.ndim) if d not in rc and d not in rb]
            batch = tuple(lhs.shape[d] for d in lb)
            m = int(np.prod([lhs.shape[d] for d in lf]))
            k = int(np.prod([lhs.shape[d] for d in lc]))
            n = int(np.prod([rhs.shape[d] for d in rf]))
            left = lax.transpose(lhs, (*lb, *lf, *lc)).reshape((*batch, m, k, 1))
            right = lax.transpose(rhs, (*rb, *rc, *rf)).reshape((*batch, 1, k, n))
            out = (left * right).sum(axis=-2)
            free = tuple(lhs.shape[d] for d in lf) + tuple(rhs.shape[d] for d in rf)
            return out.reshape(batch + free)

        lowered = mlir.lower_fun(as_sum, multiple_results=False)

        def rule(ctx, lhs, rhs, *, dimension_numbers, **params):
            contracted = dimension_numbers[0][0]
            size = int(np.prod([ctx.avals_in[0].shape[d] for d in contracted]))
            if size <= max_contraction:
                return lowered(ctx, lhs, rhs, dimension_numbers=dimension_numbers)
            return default(ctx, lhs, rhs, dimension_numbers=dimension_numbers, **params)

        mlir.register_lowering(lax.dot_general_p, rule, platform="cpu")

    rows = []
    lanes = 16 if quick else 128
    for name in ("arm_rise", "vessel_ndo"):
        loop = load_config(CONFIGS / f"{name}.toml", []).loop
        loops = jax.tree.map(lambda *x: jnp.stack(x), *[loop] * lanes)
        ys = jax.vmap(lambda lp: lp.init())(loops)
        params, static = eqx.partition(loops, eqx.is_array)

        def field(params, ys, static=static):
            batch = eqx.combine(params, static)
            return jax.vmap(lambda lp, y: lp.vector_field(0.1, y))(batch, ys)

        entry = jax.jit(field).lower(params, ys).compile().as_text().split("ENTRY")[1]
        times = [
            per_evaluation(lambda lp, y: lp.vector_field(0.1, y), loops, ys, 3) for _ in range(3)
        ]
        rows.append(
            {
                "case": "dot_lowering",
                "field": name,
                "lowering": f"sum for contraction <= {max_contraction}"
                if max_contraction > 0
                else "XLA dot",
                "batch": lanes,
                **{
                    column: sum(1 for line in entry.splitlines() if f" {op}(" in line)
                    for op, column in ENTRY_OPS.items()
                },
                "us_per_lane": min(times),
                "us_per_lane_all": times,
            }
        )
    return rows


def main():
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--max-contraction", type=int, default=16)
    p.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child is not None:
        print(json.dumps(measure(args.child, args.quick)))
        return
    report = Reporter("dot_lowering", args)
    here = Path(__file__).resolve().parent
    for contraction in (0, args.max_contraction):
        command = [sys.executable, str(here / "dot_lowering.py"), "--child", str(contraction)]
        if args.quick:
            command.append("--quick")
        out = subprocess.run(
            command, cwd=here, check=True, capture_output=True, text=True, env=os.environ.copy()
        )
        for row in json.loads(out.stdout.strip().splitlines()[-1]):
            report.emit(row)
    report.table(
        ["field", "lowering", "batch", *ENTRY_OPS.values(), "us_per_lane"],
        "Batched vector field per lane, by the lowering of dot_general",
    )


if __name__ == "__main__":
    main()
