"""Cost of one gradient of a tuning loss relative to one forward rollout, reverse and forward
mode, against the horizon: wall time (compiled, steady state) and XLA's temporary memory of the
compiled function.

    python benchmarks/gradient.py [--quick] [--jsonl results.jsonl]

The loss is `configs/tuning/arm_rise_gains.toml` (6 gains of the arm, RMSE + energy, sgn
smoothed to width 0.05), i.e. exactly what `robust-adp tune` differentiates.
"""

import time

from _common import CONFIGS, Reporter, parser, setup_jax, steady

jax = setup_jax()

import dataclasses  # noqa: E402

import diffrax as dfx  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from robust_adp.app.tune import read_tune_spec  # noqa: E402
from robust_adp.tune._tune import Rollout  # noqa: E402


def compiled(fn, x):
    began = time.perf_counter()
    c = jax.jit(fn).lower(x).compile()
    seconds = time.perf_counter() - began
    analysis = c.memory_analysis()
    temp = None if analysis is None else int(analysis.temp_size_in_bytes)
    return c, seconds, temp


def case(report, t1, args):
    spec, study = read_tune_spec(CONFIGS / "tuning" / "arm_rise_gains.toml", [f"sim.t1={t1}"])
    rollout = Rollout(study.loop, spec.parameters(), study.sim, gradient="reverse")
    # The weighted terms without the normalisation by their initial values (a constant).
    objective = dataclasses.replace(spec.objective.objective(), normalise=False)
    names = list(rollout.initial)
    x0 = jnp.array([rollout.initial[n] for n in names])

    def loss(x, adjoint):
        values = {n: x[i] for i, n in enumerate(names)}
        per_scenario = rollout.map(lambda t: objective(t, settings=study.metrics), values, adjoint)
        return jnp.mean(per_scenario)

    values = {n: x0[i] for i, n in enumerate(names)}
    count = jax.jit(lambda v: rollout.map(lambda t: t.num_steps, v, dfx.ForwardMode()))
    steps = int(count(values).max())
    auto = int(1.5 * steps) + 64  # what `robust-adp tune` uses (checkpoints = "auto")
    modes = {
        "forward rollout": lambda x: loss(x, dfx.RecursiveCheckpointAdjoint()),
        "reverse gradient (diffrax default checkpoints)": jax.grad(
            lambda x: loss(x, dfx.RecursiveCheckpointAdjoint())
        ),
        f"reverse gradient ({auto} checkpoints, auto)": jax.grad(
            lambda x: loss(x, dfx.RecursiveCheckpointAdjoint(checkpoints=auto))
        ),
        "forward-mode gradient": jax.jacfwd(lambda x: loss(x, dfx.ForwardMode())),
    }
    base_time = None
    for mode, fn in modes.items():
        c, compile_s, temp = compiled(fn, x0)
        jax.block_until_ready(c(x0))
        seconds, _ = steady(lambda c=c: jax.block_until_ready(c(x0)), args.repeats)
        if mode == "forward rollout":
            base_time = seconds
        report.emit(
            {
                "case": "gradient",
                "t1": t1,
                "mode": mode,
                "steps": steps,
                "parameters": len(names),
                "compile_s": compile_s,
                "seconds": seconds,
                "cost_in_forward_rollouts": None if base_time is None else seconds / base_time,
                "temp_MB": None if temp is None else temp / 2**20,
            }
        )
    return base_time


def main():
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--horizons", type=float, nargs="+", default=None, help="t1 values (s)")
    args = p.parse_args()
    report = Reporter("gradient", args)
    horizons = args.horizons or ([0.5, 1.0] if args.quick else [1.0, 5.0, 10.0, 35.0])
    for t1 in horizons:
        case(report, t1, args)
    report.table(
        [
            "t1",
            "mode",
            "steps",
            "parameters",
            "compile_s",
            "seconds",
            "cost_in_forward_rollouts",
            "temp_MB",
        ],
        "Gradient of the arm tuning loss (6 gains) against one forward rollout",
        cases={"gradient"},
    )


if __name__ == "__main__":
    main()
