"""Sweep throughput of the arm study against batch size, and the headline comparison of a
256-variant arm sweep with a plain SciPy loop and a compiled (numba) scalar loop at equal
accuracy of the learned weights.

    python benchmarks/throughput.py [--quick] [--jsonl results.jsonl]

Every number is wall time on the machine it runs on, compile excluded (reported separately).
Per-variant times divide the wall time of the whole batch by its size. The JAX path is the
sweep engine's (`robust_adp.sweep`): one jitted lockstep batch per device, one host thread
each; the headline also times each variant on its own steps (vmapped solves).
"""

import dataclasses
import sys
import time

from _common import CONFIGS, Reporter, host_devices, parser, setup_jax, steady

host_devices()
jax = setup_jax()

import numpy as np  # noqa: E402

from robust_adp import Grid, Zip, sweep  # noqa: E402
from robust_adp.config import load_config  # noqa: E402

sys.path.insert(0, str(CONFIGS.parent / "tests"))
import scipy_reference as ref  # noqa: E402

# Tsit5 evaluates the vector field 6 times per step attempt (7 stages, first same as last).
EVALS_PER_STEP = 6


def gains(count: int) -> list[tuple[float, float]]:
    """`count` (ks, beta) pairs on a grid around the thesis's (210, 5)."""
    side = int(np.ceil(np.sqrt(count)))
    grid = [(ks, b) for ks in np.linspace(180, 240, side) for b in np.linspace(4.0, 6.0, side)]
    pick = np.linspace(0, len(grid) - 1, count).round().astype(int)
    return [grid[i] for i in pick]


def study(t1, rtol, solver="tsit5", name="arm_rise", extra=()):
    sets = [f"sim.t1={t1}", f"sim.rtol={rtol}", f"sim.atol={rtol}", f"sim.solver='{solver}'"]
    return load_config(CONFIGS / f"{name}.toml", sets + list(extra))


def gain_axes(pairs):
    """The (ks, beta) pairs as one zipped axis."""
    ks, beta = zip(*pairs, strict=True)
    return [Zip((Grid("controller.ks", ks), Grid("controller.beta", beta)))]


def identical_axes(study_, count):
    """`count` copies of the base loop (its first initial-state entry swept over one value)."""
    name = dataclasses.fields(study_.loop.initial)[0].name
    value = float(getattr(study_.loop.initial, name)[0])
    return [Grid(f"initial.{name}.0", [value] * count)]


def run_batch(study_, axes, devices, repeats, stepping="lockstep"):
    """Compile, then time `sweep`; returns (compile s, steady s, the sweep's dataset)."""
    count = 1
    for axis in axes:
        count *= len(axis.axes[0].values) if isinstance(axis, Zip) else len(axis.values)

    def run():
        return sweep(
            study_.loop,
            axes,
            sim=study_.sim,
            metrics=study_.metrics,
            chunk_size=count,
            devices=devices,
            stepping=stepping,
        )

    began = time.perf_counter()
    out = run()
    first = time.perf_counter() - began
    best, times = steady(run, repeats)
    run_batch.last_times = times
    return first - best, best, out


def weights(out, k=0):
    return np.concatenate(
        [out["final_critic_weights"].values[k], out["final_actor_weights"].values[k]]
    )


def rel(a, b):
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def scan(report, args):
    t1 = 0.5 if args.quick else 2.0
    sizes = [1, 8, 32] if args.quick else [1, 4, 16, 64, 256, 1024]
    all_devices = jax.local_devices()
    for devices in ([all_devices[0]], all_devices):
        for n in sizes:
            compile_s, wall, out = run_batch(
                study(t1, 1e-7), gain_axes(gains(n)), devices, args.repeats
            )
            steps = float(np.sum(out["num_steps"]))
            report.emit(
                {
                    "case": "scan",
                    "devices": len(devices),
                    "batch": n,
                    "t1": t1,
                    "compile_s": compile_s,
                    "wall_s": wall,
                    "variants_per_s": n / wall,
                    "ms_per_variant": 1e3 * wall / n,
                    "rhs_evals_per_s": EVALS_PER_STEP * steps / wall,
                }
            )


def scipy_run(ks, beta, t1, rtol):
    """One SciPy RK45 variant including its metrics (signals on the 1 ms grid)."""
    began = time.perf_counter()
    t_eval = np.round(np.arange(0, t1 + 5e-4, 1e-3), 10)
    out = ref.arm_closed_loop(t_eval, ks=(ks, ks), beta=beta, method="RK45", rtol=rtol, atol=rtol)
    rmse = float(np.sqrt(np.mean(np.sum(out["e1"] ** 2, axis=1))))
    energy = float(np.sum(out["tau"] ** 2))
    wall = time.perf_counter() - began
    w = np.concatenate([out["Wc"][-1], out["Wa"][-1]])
    return wall, w, rmse, energy, int(out["nfev"])


def headline(report, args):
    t1 = 5.0 if args.quick else 35.0
    n = 16 if args.quick else 256
    pairs = gains(n)
    base = (210.0, 5.0)
    reference = study(t1, 1e-11, solver="dopri8")
    _, _, ref_out = run_batch(
        reference, gain_axes([base]), [jax.local_devices()[0]], 1, "independent"
    )
    w_ref = weights(ref_out)
    if not np.all(np.isfinite(w_ref)):
        raise SystemExit("the Dopri8 reference run failed; no accuracy to compare at")

    batch = (study(t1, 1e-7), gain_axes([base] + pairs[1:]))
    # The sweep default (lockstep: the variants on a device share their steps), and each
    # variant on its own steps (`stepping = "independent"`: tsit5 unrolled, vmapped solves).
    # The thesis variant's weights error is measured inside its batch in both cases, and each
    # is compared with the baselines at its own accuracy.
    ours = {}
    for stepping in ("independent", "lockstep"):
        compile_s, wall, out = run_batch(*batch, jax.local_devices(), args.repeats, stepping)
        ours[stepping] = (wall / n, rel(weights(out, 0), w_ref))
        report.emit(
            {
                "case": "headline",
                "method": f"robust-adp tsit5 rtol=1e-7, {stepping} (all devices)",
                "variants": n,
                "t1": t1,
                "compile_s": compile_s,
                "s_per_variant": wall / n,
                "s_per_variant_repeats": [t / n for t in run_batch.last_times],
                "weights_rel_error": ours[stepping][1],
                "rhs_evals_per_variant": EVALS_PER_STEP * float(np.mean(out["num_steps"])),
            }
        )

    # SciPy: per mode of ours, the loosest tolerance whose weights are as accurate.
    scipy_errors = {}
    for rtol in [1e-6, 1e-7] if args.quick else [1e-6, 1e-7, 1e-8]:
        s_wall, w, _, _, nfev = scipy_run(*base, t1, rtol)
        scipy_errors[rtol] = (rel(w, w_ref), s_wall)
        report.emit(
            {
                "case": "scipy_accuracy",
                "method": f"scipy RK45 rtol={rtol:g}",
                "t1": t1,
                "s_per_variant": s_wall,
                "weights_rel_error": scipy_errors[rtol][0],
                "rhs_evals_per_variant": nfev,
            }
        )
    samples = 1 if args.quick else 3
    scipy_times = {}
    for stepping, (ours_per, ours_error) in ours.items():
        good = [r for r, (e, _) in scipy_errors.items() if e <= ours_error]
        rtol = max(good) if good else min(scipy_errors)
        if rtol not in scipy_times:
            scipy_times[rtol] = [scipy_errors[rtol][1]] + [
                scipy_run(*p, t1, rtol)[0] for p in pairs[1:samples]
            ]
        times = scipy_times[rtol]
        report.emit(
            {
                "case": "headline",
                "method": f"scipy RK45 rtol={rtol:g} (plain loop, 1 core)",
                "against": stepping,
                "variants": len(times),
                "t1": t1,
                "s_per_variant": float(np.mean(times)),
                "s_per_variant_samples": times,
                "speedup_of_ours": float(np.mean(times)) / ours_per,
                "speedup_range": [min(times) / ours_per, max(times) / ours_per],
            }
        )

    try:
        import _numba_loops as nb
    except ImportError as error:
        report.emit({"case": "headline", "method": "numba", "skipped": str(error)})
        return
    compile_nb = nb.warmup()
    numba_errors = {}
    # dt = 1 ms / k (the metric samples must fall on steps), coarsest first, until one is as
    # accurate as the more accurate of ours.
    for dt in [1e-3 / k for k in (1, 2, 4, 5, 6, 7, 8, 10, 12, 16)]:
        params = [nb.arm_params(ks=(base[0], base[0]), beta=base[1])]
        began = time.perf_counter()
        res = nb.arm_batch(params, t1, dt)
        one = time.perf_counter() - began
        w = res["final_state"][0][ref.ARM_SLICES["Wc"].start : ref.ARM_SLICES["Wa"].stop]
        numba_errors[dt] = rel(w, w_ref) if res["ok"][0] else float("inf")
        report.emit(
            {
                "case": "numba_accuracy",
                "method": f"numba rk4 dt={dt:g}",
                "t1": t1,
                "s_per_variant_single": one,
                "weights_rel_error": numba_errors[dt],
            }
        )
        if numba_errors[dt] <= min(e for _, e in ours.values()):
            break
    params = [nb.arm_params(ks=(ks, ks), beta=b) for ks, b in pairs]
    numba_times = {}
    for stepping, (ours_per, ours_error) in ours.items():
        good = [dt for dt, e in numba_errors.items() if e <= ours_error]
        dt = max(good) if good else min(numba_errors)
        if dt not in numba_times:
            numba_times[dt] = steady(lambda dt=dt: nb.arm_batch(params, t1, dt), args.repeats)
        nb_wall, nb_times = numba_times[dt]
        report.emit(
            {
                "case": "headline",
                "method": f"numba rk4 dt={dt:g} (prange, all cores)",
                "against": stepping,
                "variants": n,
                "t1": t1,
                "compile_s": compile_nb,
                "s_per_variant": nb_wall / n,
                "s_per_variant_repeats": [t / n for t in nb_times],
                "speedup_of_ours": nb_wall / n / ours_per,
            }
        )


def main():
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--only", choices=["scan", "headline"], default=None)
    args = p.parse_args()
    report = Reporter("throughput", args)
    if args.only != "headline":
        scan(report, args)
    if args.only != "scan":
        headline(report, args)
    report.table(
        [
            "devices",
            "batch",
            "t1",
            "compile_s",
            "ms_per_variant",
            "variants_per_s",
            "rhs_evals_per_s",
        ],
        "Throughput against batch size (arm RISE, tsit5 rtol=1e-7)",
        cases={"scan"},
    )
    report.table(
        [
            "case",
            "method",
            "against",
            "variants",
            "t1",
            "s_per_variant",
            "weights_rel_error",
            "speedup_of_ours",
        ],
        "Headline: per-variant time at equal accuracy of the final weights",
        cases={"headline", "scipy_accuracy", "numba_accuracy"},
    )


if __name__ == "__main__":
    main()
