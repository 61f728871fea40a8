"""Where the time of one batched solver step goes: the vector field alone, a bare diffrax
solve with diffrax's Tsit5 and with the unrolled Tsit5, with the step clipping at the probing
switch-off, the full `simulate` (metric samples on the 1 ms grid), and the lockstep batch
(one solve, common steps); per lane and step.

    python benchmarks/step_cost.py [--quick] [--jsonl results.jsonl]

Arm RISE, rtol = atol = 1e-7, batch 128 on one device (`--quick`: batch 16, 1 s). Then the
vessel with the NDO (`configs/vessel_ndo.toml`, 5 s, `--quick` 0.5 s): its vector field, its
covariance-reset condition against the `eigvalsh` it replaced, and `simulate` per lane-step.

The floor: XLA's own count of the floating-point operations of one batched vector-field
evaluation per lane (`cost_analysis`), against the rate one device of this CPU reaches on
fused elementwise multiply-adds (a jitted chain of `x * a + b` on a cache-resident vector):
the time an evaluation would take if it ran at that rate, and how far the measured one is;
and the arm's vector field in parts (error system, actor-critic, RISE, plant).
"""

from _common import CONFIGS, Reporter, parser, setup_jax, steady

jax = setup_jax()

import diffrax as dfx  # noqa: E402
import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from robust_adp.app.config import load_config  # noqa: E402
from robust_adp.engine._lockstep import simulate_lockstep  # noqa: E402
from robust_adp.engine._simulate import simulate  # noqa: E402
from robust_adp.engine._tsit5 import UnrolledTsit5  # noqa: E402


def main():
    args = parser(__doc__.splitlines()[0]).parse_args()
    report = Reporter("step_cost", args)
    t1, n = (1.0, 16) if args.quick else (5.0, 128)
    config = load_config(CONFIGS / "arm_rise.toml", [f"sim.t1={t1}"])
    loop = config.loop
    loops = jax.tree.map(lambda *x: jnp.stack(x), *[loop] * n)
    pid = dfx.PIDController(rtol=1e-7, atol=1e-7)
    clipped = dfx.ClipStepSizeController(pid, jump_ts=loop.jump_times())

    def bare(solver, controller):
        def run(l):
            return dfx.diffeqsolve(
                dfx.ODETerm(l.vector_field),
                solver,
                0.0,
                t1,
                None,
                l.init(),
                args=l,
                saveat=dfx.SaveAt(t1=True),
                stepsize_controller=controller,
                max_steps=1_000_000,
                throw=False,
            ).stats["num_steps"]

        return run

    options = config.sim.simulate_options() | {"output_dt": t1}
    unrolled = config.sim.without_reverse_mode().simulate_options() | {"output_dt": t1}
    cases = {
        "bare solve, dfx.Tsit5, PID": bare(dfx.Tsit5(), pid),
        "bare solve, tsit5_unrolled, PID": bare(UnrolledTsit5(), pid),
        "bare solve, tsit5_unrolled, PID + jump clipping": bare(UnrolledTsit5(), clipped),
        "simulate (tsit5_unrolled, 1 ms samples)": lambda l: simulate(l, t1, **unrolled).num_steps,
        "simulate (dfx.Tsit5, 1 ms samples)": lambda l: simulate(l, t1, **options).num_steps,
    }
    batched = {name: eqx.filter_jit(eqx.filter_vmap(fn)) for name, fn in cases.items()}
    batched["simulate lockstep (dfx.Tsit5, 1 ms samples, common steps)"] = eqx.filter_jit(
        lambda l: simulate_lockstep(l, t1, **options).num_steps
    )
    for name, f in batched.items():
        steps = int(jax.block_until_ready(f(loops))[0])
        seconds, _ = steady(lambda f=f: jax.block_until_ready(f(loops)), args.repeats)
        report.emit(
            {
                "case": "step",
                "what": name,
                "batch": n,
                "steps": steps,
                "us_per_lane_step": 1e6 * seconds / n / steps,
            }
        )

    ys = jax.vmap(lambda l: l.init())(loops)
    report.emit(
        {
            "case": "step",
            "what": "vector field alone (per evaluation)",
            "batch": n,
            "us_per_lane_step": per_evaluation(
                lambda l, y: l.vector_field(0.1, y), loops, ys, args.repeats
            ),
        }
    )
    ablation(report, loops, ys, args.repeats)
    peak = peak_flops(args.repeats)
    report.emit({"case": "peak", "what": "fused multiply-add chain, one device", "gflops": peak})
    floor(report, "arm RISE", loops, ys, peak, args.repeats)
    vessel(report, args, n, peak)
    report.table(
        ["what", "batch", "steps", "us_per_lane_step"], "Cost per lane and step", cases={"step"}
    )
    report.table(
        ["what", "batch", "us_per_lane_eval"],
        "The arm's vector field in parts (per lane)",
        cases={"ablation"},
    )
    report.table(
        ["what", "flops_per_eval", "floor_us", "us_per_lane_eval", "times_floor"],
        f"Vector field against the floor ({peak:.3g} GFLOP/s per device, measured)",
        cases={"floor"},
    )


def ablation(report, loops, ys, repeats):
    """The arm's batched vector field in parts, per lane: what each component costs with
    the error signals it needs (XLA prunes the rest), interleaved over three rounds."""

    def errors(loop, y):
        return loop.error_system(loop.model, y.plant, loop.reference, y.reference)

    def learner(loop, y):
        return loop.learner(errors(loop, y), y.learner)

    def controller(loop, y):
        feedback = errors(loop, y).feedback
        inputs = loop.controller_inputs(y.plant, y.reference, feedback)
        return loop.controller.control(0.1, inputs, y.controller)

    def plant(loop, y):
        return loop.plant.vector_field(y.plant, jnp.ones(2), jnp.zeros(2))

    parts = {
        "whole vector field": lambda loop, y: loop.vector_field(0.1, y),
        "error system": errors,
        "error system + actor-critic (3.20)-(3.26)": learner,
        "error system + RISE": controller,
        "plant alone": plant,
    }
    times = {name: [] for name in parts}
    for _ in range(3):
        for name, fn in parts.items():
            times[name].append(per_evaluation(fn, loops, ys, repeats))
    for name, values in times.items():
        report.emit(
            {
                "case": "ablation",
                "what": f"arm: {name}",
                "batch": jax.tree.leaves(ys)[0].shape[0],
                "us_per_lane_eval": min(values),
                "us_per_lane_eval_rounds": values,
            }
        )


def peak_flops(repeats: int) -> float:
    """GFLOP/s of one device on a fused chain of multiply-adds over a cache-resident vector."""
    size, chain, count = 4096, 64, 2000

    def many(x):
        def body(i, x):
            for _ in range(chain):
                x = x * 0.999999 + 1e-7
            return x

        return jax.lax.fori_loop(0, count, body, x)

    f = jax.jit(many)
    x = jnp.ones(size)
    jax.block_until_ready(f(x))
    seconds, _ = steady(lambda: jax.block_until_ready(f(x)), repeats)
    return 2 * size * chain * count / seconds / 1e9


def floor(report, name, loops, ys, peak, repeats):
    """XLA's FLOP count of one lane's evaluation of the vector field, its time at `peak`, and the
    measured time per lane (`per_evaluation`)."""
    lanes = jax.tree.leaves(ys)[0].shape[0]
    params, static = eqx.partition(loops, eqx.is_array)

    def field(params, ys):
        batch = eqx.combine(params, static)
        return jax.vmap(lambda loop, y: loop.vector_field(0.1, y))(batch, ys)

    cost = jax.jit(field).lower(params, ys).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    flops = float(cost["flops"]) / lanes
    measured = per_evaluation(lambda l, y: l.vector_field(0.1, y), loops, ys, repeats)
    floor_us = flops / (peak * 1e3)
    report.emit(
        {
            "case": "floor",
            "what": f"{name}: vector field",
            "batch": lanes,
            "flops_per_eval": flops,
            "floor_us": floor_us,
            "us_per_lane_eval": measured,
            "times_floor": measured / floor_us,
        }
    )


def per_evaluation(fn, loops, ys, repeats):
    """Microseconds per lane of one batched call of `fn(loop, y)`, in a jitted loop."""
    count = 200

    def many(loops, ys):
        def body(i, total):
            shifted = jax.tree.map(lambda a: a + 1e-12 * i, ys)
            out = jax.vmap(fn)(loops, shifted)
            return total + sum(jnp.sum(x) for x in jax.tree.leaves(out))

        return jax.lax.fori_loop(0, count, body, 0.0)

    f = eqx.filter_jit(many)
    jax.block_until_ready(f(loops, ys))
    seconds, _ = steady(lambda: jax.block_until_ready(f(loops, ys)), repeats)
    return 1e6 * seconds / count / jax.tree.leaves(ys)[0].shape[0]


def vessel(report, args, n, peak):
    t1 = 0.5 if args.quick else 5.0
    config = load_config(CONFIGS / "vessel_ndo.toml", [f"sim.t1={t1}"])
    loop = config.loop
    loops = jax.tree.map(lambda *x: jnp.stack(x), *[loop] * n)
    ys = jax.vmap(lambda l: l.init())(loops)
    phi1 = loop.learner.covariance_policy.phi1
    floor(report, "vessel+NDO", loops, ys, peak, args.repeats)
    cases = {
        "vessel+NDO: vector field alone (per evaluation)": lambda l, y: l.vector_field(0.1, y),
        "vessel+NDO: reset condition, LDL' margin (per evaluation)": (
            lambda l, y: l.event_condition(y)
        ),
        "vessel+NDO: reset condition, eigvalsh (per evaluation)": (
            lambda l, y: jnp.linalg.eigvalsh(y.learner.covariance)[0] - phi1
        ),
    }
    for name, fn in cases.items():
        report.emit(
            {
                "case": "step",
                "what": name,
                "batch": n,
                "us_per_lane_step": per_evaluation(fn, loops, ys, args.repeats),
            }
        )
    options = config.sim.without_reverse_mode().simulate_options() | {"output_dt": t1}
    f = eqx.filter_jit(eqx.filter_vmap(lambda l: simulate(l, t1, **options).num_steps))
    steps = int(jax.block_until_ready(f(loops))[0])
    seconds, _ = steady(lambda: jax.block_until_ready(f(loops)), args.repeats)
    report.emit(
        {
            "case": "step",
            "what": "vessel+NDO: simulate (tsit5_unrolled, 1 ms samples, reset events)",
            "batch": n,
            "steps": steps,
            "us_per_lane_step": 1e6 * seconds / n / steps,
        }
    )


if __name__ == "__main__":
    main()
