"""One lane of the 35 s thesis arm: where the time of a single trajectory goes, against the
compiled Dormand-Prince 5(4) of `_numba_adaptive.py` on one thread at matched accuracy.

    python benchmarks/single_lane.py [--quick] [--rounds 5] [--jsonl f]

`simulate` of `configs/arm_rise.toml` (one variant, jitted, `dfx.ForwardMode()`), through
diffrax's loop and through the forward-mode integration loop (`robust_adp/engine/_integrate.py`),
with the metrics from the 1 ms samples or from their integrals beside the state, and the
same loop as a lockstep batch of one. Per case: the wall time, the steps, the time per step,
and that time split into the vector field's evaluations (six per step, each at the cost of
one evaluation of the field alone, measured in a jitted loop of evaluations) and the rest
(the step's own arithmetic, the step-size control, the dense output, the samples, the
loop's bookkeeping). numba's Dormand-Prince at the loosest tolerance at least as accurate in
the final weights (against Dopri8 at 1e-11) runs the same trajectory on one thread. All
cases are timed once per round in an order rotated round by round, in one process; each
ratio is formed within a round and its median and range over the rounds reported, of the
wall times and of the process's CPU times (which a machine shared with other work inflates
less).
"""

import sys
import time

from _common import CONFIGS, Reporter, parser, setup_jax

jax = setup_jax()

import diffrax as dfx  # noqa: E402
import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from robust_adp.app.config import load_config  # noqa: E402
from robust_adp.engine._lockstep import simulate_lockstep  # noqa: E402
from robust_adp.engine._simulate import (  # noqa: E402
    _problem,
    _simulate_diffrax,
    _Window,
    simulate,
    time_grid,
)
from robust_adp.engine._tsit5 import UnrolledTsit5  # noqa: E402

sys.path.insert(0, str(CONFIGS.parent / "tests"))
import scipy_reference as ref  # noqa: E402

EVALS_PER_STEP = 6
WEIGHTS = slice(ref.ARM_SLICES["Wc"].start, ref.ARM_SLICES["Wa"].stop)


def main():
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--rounds", type=int, default=5, help="interleaved rounds")
    args = p.parse_args()
    report = Reporter("single_lane", args)
    t1 = 5.0 if args.quick else 35.0
    rounds = 1 if args.quick else args.rounds
    study = load_config(CONFIGS / "arm_rise.toml", [f"sim.t1={t1}"])
    loop = study.loop
    options = study.sim.simulate_options() | {"output_dt": t1}
    forward = dfx.ForwardMode()

    def diffrax_loop(solver):
        # `simulate` with `dfx.ForwardMode()` before the forward-mode integration loop.
        problem = _problem(loop, 0.0, False, ("tracking_error", "plant_input"))
        sample_ts = jnp.asarray(time_grid(0.0, t1, study.sim.sample_dt))
        output_ts = jnp.asarray(time_grid(0.0, t1, t1))
        o = options
        window = _Window(
            0.0, t1, solver, o["stepsize_controller"], o["dt0"], o["max_steps"],
            o["max_events"], sample_ts, output_ts,
        )  # fmt: skip
        return lambda l: _simulate_diffrax(l, problem, window, False, forward)

    def ours(solver, **extra):
        o = options | {"solver": solver, "adjoint": forward} | extra
        return lambda l: simulate(l, t1, **o)

    def batch_of_one(l):
        o = options | {"solver": UnrolledTsit5(), "adjoint": forward, "integrals": True}
        loops = jax.tree.map(lambda x: x[None], l)
        return simulate_lockstep(loops, t1, **(o | {"sample_dt": None}))

    cases = {
        "diffrax loop, dfx.Tsit5, 1 ms samples": diffrax_loop(dfx.Tsit5()),
        "diffrax loop, tsit5_unrolled, 1 ms samples": diffrax_loop(UnrolledTsit5()),
        "forward loop, dfx.Tsit5, 1 ms samples": ours(dfx.Tsit5()),
        "forward loop, tsit5_unrolled, 1 ms samples": ours(UnrolledTsit5()),
        "forward loop, tsit5_unrolled, integrals": ours(
            UnrolledTsit5(), integrals=True, sample_dt=None
        ),
        "lockstep batch of 1, tsit5_unrolled, integrals": batch_of_one,
    }
    compiled, steps = {}, {}
    for name, fn in cases.items():
        f = eqx.filter_jit(fn)
        began = time.perf_counter()
        traj = jax.block_until_ready(f(loop))
        report.emit({"case": "compile", "what": name, "seconds": time.perf_counter() - began})
        compiled[name] = f
        steps[name] = int(np.ravel(traj.num_steps)[0])
    field = FieldCost(loop)

    # The compiled baseline on one thread: its loosest tolerance as accurate as ours.
    baseline, dp5_label = _numba_dp5(report, t1, study)
    calls = {name: (lambda f=f: jax.block_until_ready(f(loop))) for name, f in compiled.items()}
    if baseline is not None:
        calls[dp5_label] = baseline
    calls["vector field alone"] = field
    order = list(calls)
    times = {key: [] for key in order}
    cpu = {key: [] for key in order}
    for r in range(rounds):
        for key in order[r % len(order) :] + order[: r % len(order)]:
            began, began_cpu = time.perf_counter(), time.process_time()
            value = calls[key]()
            times[key].append(value if key == "vector field alone" else time.perf_counter() - began)
            cpu[key].append(time.process_time() - began_cpu)
    field_us = float(np.median(times["vector field alone"]))
    for name in compiled:
        per = times[name]
        wall = float(np.median(per))
        per_step = 1e6 * wall / steps[name]
        row = {
            "case": "lane",
            "what": name,
            "t1": t1,
            "steps": steps[name],
            "s": wall,
            "s_rounds": per,
            "cpu_s": float(np.median(cpu[name])),
            "us_per_step": per_step,
            "field_us_per_step": EVALS_PER_STEP * field_us,
            "rest_us_per_step": per_step - EVALS_PER_STEP * field_us,
        }
        if baseline is not None:
            ratios = [o / b for o, b in zip(per, times[dp5_label], strict=True)]
            cpu_ratios = [o / b for o, b in zip(cpu[name], cpu[dp5_label], strict=True)]
            row.update(
                times_dp5=float(np.median(ratios)),
                times_dp5_range=[min(ratios), max(ratios)],
                cpu_times_dp5=float(np.median(cpu_ratios)),
            )
        report.emit(row)
    report.emit({"case": "field", "what": "vector field alone (one lane)", "us_per_eval": field_us})
    if baseline is not None:
        report.emit(
            {
                "case": "lane",
                "what": dp5_label,
                "t1": t1,
                "s": float(np.median(times[dp5_label])),
                "s_rounds": times[dp5_label],
                "cpu_s": float(np.median(cpu[dp5_label])),
            }
        )
    report.table(
        [
            "what",
            "steps",
            "s",
            "us_per_step",
            "field_us_per_step",
            "rest_us_per_step",
            "times_dp5",
            "cpu_times_dp5",
        ],
        f"One lane of the arm, {t1:g} s (median of {rounds} interleaved rounds)",
        cases={"lane"},
    )


class FieldCost:
    """Microseconds per evaluation of one lane's vector field, in a jitted loop of
    evaluations (each at a slightly shifted state, so none is hoisted)."""

    def __init__(self, loop, count: int = 2000):
        def many(l, y):
            def body(i, total):
                shifted = jax.tree.map(lambda a: a + 1e-12 * i, y)
                out = l.vector_field(0.1, shifted)
                return total + sum(jnp.sum(x) for x in jax.tree.leaves(out))

            return jax.lax.fori_loop(0, count, body, 0.0)

        self.loop, self.count, self.f = loop, count, eqx.filter_jit(many)
        jax.block_until_ready(self.f(loop, loop.init()))

    def __call__(self) -> float:
        began = time.perf_counter()
        jax.block_until_ready(self.f(self.loop, self.loop.init()))
        return 1e6 * (time.perf_counter() - began) / self.count


def _numba_dp5(report, t1, study):
    """numba Dormand-Prince on one thread at the loosest tolerance at least as accurate as
    ours in the final weights (None where numba is missing)."""
    try:
        import _numba_adaptive as nba
        import _numba_loops as nb
        import numba
    except ImportError:
        report.emit({"case": "lane", "what": "numba", "skipped": "numba not installed"})
        return None, None
    numba.set_num_threads(1)
    nba.warmup()
    reference = load_config(
        CONFIGS / "arm_rise.toml",
        [f"sim.t1={t1}", "sim.solver='dopri8'", "sim.rtol=1e-11", "sim.atol=1e-11"],
    )
    truth = eqx.filter_jit(lambda l: simulate(l, t1, **reference.sim.simulate_options()))(
        reference.loop
    )
    w_ref = np.concatenate(
        [truth.final_state.learner.critic_weights, truth.final_state.learner.actor_weights]
    )
    ours = eqx.filter_jit(
        lambda l: simulate(
            l,
            t1,
            **(study.sim.simulate_options() | {"adjoint": dfx.ForwardMode(), "output_dt": t1}),
        )
    )(study.loop)
    w_ours = np.concatenate(
        [ours.final_state.learner.critic_weights, ours.final_state.learner.actor_weights]
    )
    error = float(np.max(np.abs(w_ours - w_ref)) / np.max(np.abs(w_ref)))
    params = [nb.arm_params()]
    for tol in [1e-5, 3e-6, 1e-6, 3e-7, 1e-7, 3e-8, 1e-8]:
        res = nba.arm_batch_adaptive(params, t1, tol, tol)
        w = res["final_state"][0][WEIGHTS]
        their = float(np.max(np.abs(w - w_ref)) / np.max(np.abs(w_ref)))
        if their <= error:
            break
    report.emit(
        {
            "case": "accuracy",
            "what": f"ours tsit5 rtol={study.sim.rtol:g}; numba Dormand-Prince rtol=atol={tol:g}",
            "ours_weights_rel_error": error,
            "dp5_weights_rel_error": their,
        }
    )
    label = f"numba Dormand-Prince 5(4) rtol=atol={tol:g}, one thread"
    return (lambda: nba.arm_batch_adaptive(params, t1, tol, tol)), label


if __name__ == "__main__":
    main()
