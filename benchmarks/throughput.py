"""Sweep throughput of the arm study against batch size, and the headline comparison of a
256-variant arm sweep with what a speed-conscious user would run instead, at equal accuracy of
the learned weights: compiled adaptive solvers per trajectory over all cores (numba
Dormand-Prince 5(4), CyRK's Tsit5 driven by the same numba right-hand side), a compiled
fixed-step numba RK4 loop, and a plain SciPy loop.

    python benchmarks/throughput.py [--quick] [--rounds 5] [--only headline] [--jsonl f]

Every number is wall time on the machine it runs on, compile excluded (reported separately).
Per-variant times divide the wall time of the whole batch by its size. The JAX path is the
sweep engine's (`robust_adp.sweep`): one jitted lockstep batch per device, one host thread
each; the headline also times each variant on its own steps (vmapped solves). The headline's
methods are timed in interleaved rounds and compared round by round.
"""

import dataclasses
import sys
import time

from _common import CONFIGS, Reporter, host_devices, parser, setup_jax, steady

host_devices()
jax = setup_jax()

import numpy as np  # noqa: E402

from robust_adp import Grid, Zip  # noqa: E402
from robust_adp.app import sweep_dataset as sweep  # noqa: E402
from robust_adp.app.config import load_config  # noqa: E402

sys.path.insert(0, str(CONFIGS.parent / "tests"))
import scipy_reference as ref  # noqa: E402

# Tsit5 evaluates the vector field 6 times per step attempt (7 stages, first same as last).
EVALS_PER_STEP = 6
# Our modes in the headline: the variants on a device sharing their steps (the sweep
# default) with the metrics from the 1 ms samples or from their integrals beside the state
# (`[metrics] integrals = true`), and each variant on its own steps.
MODES = ("lockstep", "lockstep, integrals", "independent")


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
    run = _ours(study_, axes, count, stepping, devices)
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


def vessel_scan(report, args):
    """The vessel with the observer (covariance resets: each variant's own, in lockstep)
    against batch size, over both devices: the sweep's chunk. Every size is compiled first,
    then all are timed once per round in an order rotated round by round, so that a load
    that changes over the run falls on every size alike; per size the median over the
    rounds of the wall time per variant, and its ratio to the largest batch's within each
    round. The metrics from the samples (the default) at every size, and from their
    integrals (`[metrics] integrals = true`) at one."""
    t1 = 0.5 if args.quick else 2.0
    sizes = [8, 16] if args.quick else [16, 64, 256, 1024]
    cases = [(n, False) for n in sizes] + [(sizes[-2], True)]
    runs, compiles, outs = {}, {}, {}
    for n, integrals in cases:
        scales = list(np.linspace(300.0, 480.0, n))
        extra = ["metrics.integrals=true"] if integrals else []
        run = _ours(
            study(t1, 1e-8, name="vessel_ndo", extra=extra),
            [Grid("observer.gain.scale", scales)],
            n,
            "lockstep",
        )
        began = time.perf_counter()
        outs[n, integrals] = run()
        compiles[n, integrals] = time.perf_counter() - began
        runs[n, integrals] = run
    times = {case: [] for case in cases}
    for r in range(args.repeats):
        for case in cases[r % len(cases) :] + cases[: r % len(cases)]:
            began = time.perf_counter()
            runs[case]()
            times[case].append((time.perf_counter() - began) / case[0])
    largest = (sizes[-1], False)
    for n, integrals in cases:
        per = times[n, integrals]
        out = outs[n, integrals]
        steps = float(np.mean(out["num_steps"]))
        ratios = [a / b for a, b in zip(per, times[largest], strict=True)]
        report.emit(
            {
                "case": "vessel_scan",
                "devices": len(jax.local_devices()),
                "batch": n,
                "t1": t1,
                "metrics": "integrals" if integrals else "samples",
                "compile_s": compiles[n, integrals] - float(np.median(per)) * n,
                "ms_per_variant": 1e3 * float(np.median(per)),
                "ms_per_variant_rounds": [1e3 * x for x in per],
                "times_largest": float(np.median(ratios)),
                "variants_per_s": 1.0 / float(np.median(per)),
                "steps": steps,
                "events": float(np.mean(out["num_events"])),
                "rhs_evals_per_s": EVALS_PER_STEP * steps / float(np.median(per)),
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


def _ours(study_, axes, count, stepping, devices=None):
    """A call of the sweep engine over `count` variants in one chunk (all devices by
    default)."""
    return lambda: sweep(
        study_.loop,
        axes,
        sim=study_.sim,
        metrics=study_.metrics,
        chunk_size=count,
        devices=devices or jax.local_devices(),
        stepping=stepping,
    )


def _baselines(system: str):
    """The importable compiled baselines of `system` ("arm" or "vessel"): name -> (batch
    function of (params, t1, setting), the settings to try, loosest first, a label of a
    setting, the warm-up); and `_numba_loops` (None without numba)."""
    out = {}
    try:
        import _numba_loops as nb
    except ImportError:
        return out, None
    tolerances = [1e-5, 3e-6, 1e-6, 3e-7, 1e-7, 3e-8, 1e-8, 3e-9, 1e-9]
    rk4 = nb.arm_batch if system == "arm" else nb.vessel_batch
    out["numba RK4 (prange)"] = (
        lambda params, t1, dt: rk4(params, t1, dt),
        [1e-3 / k for k in (1, 2, 4, 5, 6, 7, 8, 10, 12, 16)],
        lambda dt: f"dt={dt:g}",
        nb.warmup,
    )
    try:
        import _numba_adaptive as nba

        dp5 = nba.arm_batch_adaptive if system == "arm" else nba.vessel_batch_adaptive
        out["numba Dormand-Prince 5(4) (prange)"] = (
            lambda params, t1, tol: dp5(params, t1, tol, tol),
            tolerances,
            lambda tol: f"rtol=atol={tol:g}",
            nba.warmup,
        )
    except ImportError:
        pass
    try:
        import _cyrk_loops as cy

        tsit5 = cy.arm_batch_cyrk if system == "arm" else cy.vessel_batch_cyrk
        out[f"CyRK {cy.CYRK_VERSION} Tsit5 (prange)"] = (
            lambda params, t1, tol: tsit5(params, t1, tol, tol, "Tsit5"),
            tolerances,
            lambda tol: f"rtol=atol={tol:g}",
            cy.warmup,
        )
    except ImportError:
        pass
    return out, nb


def _system(system: str, quick: bool):
    """What the headline of `system` sweeps: (t1, the config, our tolerance, the axes, the
    numba parameters of each variant as a function of `_numba_loops`, the state slices)."""
    if system == "arm":
        t1, n = (5.0, 16) if quick else (35.0, 256)
        pairs = [(210.0, 5.0)] + gains(n)[1:]  # the thesis variant first

        def numba_params(nb):
            return [nb.arm_params(ks=(ks, ks), beta=b) for ks, b in pairs]

        return t1, "arm_rise", 1e-7, gain_axes(pairs), numba_params, ref.ARM_SLICES
    t1, n = (2.0, 8) if quick else (31.42, 64)
    scales = [390.0] + list(np.linspace(300.0, 480.0, n - 1))  # the thesis's P gain first

    def numba_params(nb):
        return [nb.vessel_params(ndo=True, p_gain=g) for g in scales]

    axes = [Grid("observer.gain.scale", scales)]
    return t1, "vessel_ndo", 1e-8, axes, numba_params, ref.VESSEL_SLICES


def headline(report, args, system: str = "arm"):
    """A sweep of `system` against the baselines at equal accuracy of the final weights
    (the arm: 256 variants over 35 s; the vessel with the observer: 64 over 31.42 s).

    Each method's setting is its loosest at least as accurate as the mode of ours it is set
    against (the first variant alone, against a Dopri8 1e-11 reference). Then `rounds`
    rounds time every (method, setting) once each, in an order rotated round by round, so
    that the machine's drift falls on all of them alike; each ratio is formed within a round,
    and its median and range over the rounds are reported."""
    t1, name, tolerance, axes, numba_params, slices = _system(system, args.quick)
    rounds = 1 if args.quick else args.rounds
    first = [Grid(a.path, a.values[:1]) for a in axes] if system == "vessel" else None
    reference = study(t1, 1e-11, solver="dopri8", name=name)
    ref_axes = first if first is not None else gain_axes([(210.0, 5.0)])
    _, _, ref_out = run_batch(reference, ref_axes, [jax.local_devices()[0]], 1, "independent")
    w_ref = weights(ref_out)
    if not np.all(np.isfinite(w_ref)):
        raise SystemExit("the Dopri8 reference run failed; no accuracy to compare at")
    n = len(axes[0].axes[0].values) if isinstance(axes[0], Zip) else len(axes[0].values)

    # Ours: the sweep default (lockstep: the variants on a device share their steps) and each
    # variant on its own steps (vmapped solves); the first variant's error inside its batch.
    runs, errors, steps = {}, {}, {}
    for mode in MODES:
        stepping = mode.split(",")[0]
        extra = ["metrics.integrals=true"] if "integrals" in mode else []
        call = _ours(study(t1, tolerance, name=name, extra=extra), axes, n, stepping)
        began = time.perf_counter()
        out = call()
        compile_s = time.perf_counter() - began
        runs[mode] = call
        errors[mode] = rel(weights(out, 0), w_ref)
        steps[mode] = EVALS_PER_STEP * float(np.mean(out["num_steps"]))
        report.emit(
            {
                "case": "headline_setting",
                "system": system,
                "method": f"robust-adp tsit5 rtol={tolerance:g}, {mode}",
                "first_call_s": compile_s,
                "weights_rel_error": errors[mode],
                "rhs_evals_per_variant": steps[mode],
            }
        )

    # SciPy (the arm only): too slow for the whole batch; its loosest accurate tolerance on a
    # few variants.
    scipy_errors = {}
    for rtol in [] if system != "arm" else [1e-6, 1e-7] if args.quick else [1e-6, 1e-7, 1e-8]:
        s_wall, w, _, _, nfev = scipy_run(210.0, 5.0, t1, rtol)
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

    # The compiled baselines: accuracy of each setting on the thesis variant alone, loosest
    # first, until one is as accurate as the more accurate mode of ours.
    baselines, nb = _baselines(system)
    if nb is None:
        report.emit({"case": "headline", "method": "numba", "skipped": "numba not installed"})
    params = None if nb is None else numba_params(nb)
    params_one = None if nb is None else params[:1]
    chosen = {}  # (method, setting) -> the modes of ours it is set against
    for method, (batch, settings, label, warmup) in baselines.items():
        report.emit({"case": "compile", "method": method, "seconds": warmup()})
        accuracy = {}
        for setting in settings:
            res = batch(params_one, t1, setting)
            w = res["final_state"][0][slices["Wc"].start : slices["Wa"].stop]
            accuracy[setting] = rel(w, w_ref) if res["ok"][0] else float("inf")
            report.emit(
                {
                    "case": "baseline_accuracy",
                    "system": system,
                    "method": f"{method} {label(setting)}",
                    "t1": t1,
                    "weights_rel_error": accuracy[setting],
                    "rhs_evals_per_variant": float(np.mean(res["num_rhs"]))
                    if "num_rhs" in res
                    else None,
                }
            )
            if accuracy[setting] <= min(errors.values()):
                break
        for stepping, error in errors.items():
            good = [x for x in accuracy if accuracy[x] <= error]
            setting = good[0] if good else list(accuracy)[-1]
            chosen.setdefault((method, setting), []).append(stepping)

    # Interleaved rounds.
    calls = {("ours", stepping): call for stepping, call in runs.items()}
    for method, setting in chosen:
        batch = baselines[method][0]
        calls[(method, setting)] = lambda b=batch, x=setting: b(params, t1, x)
    order = list(calls)
    times = {key: [] for key in order}
    for r in range(rounds):
        for key in order[r % len(order) :] + order[: r % len(order)]:
            began = time.perf_counter()
            calls[key]()
            times[key].append((time.perf_counter() - began) / n)
    for stepping in runs:
        per = times[("ours", stepping)]
        report.emit(
            {
                "case": "headline",
                "system": system,
                "method": f"robust-adp tsit5 rtol={tolerance:g}, {stepping} (all devices)",
                "variants": n,
                "t1": t1,
                "s_per_variant": float(np.median(per)),
                "s_per_variant_rounds": per,
                "weights_rel_error": errors[stepping],
                "rhs_evals_per_variant": steps[stepping],
            }
        )
    for (method, setting), modes in chosen.items():
        per = times[(method, setting)]
        for stepping in modes:
            ratios = [b / o for b, o in zip(per, times[("ours", stepping)], strict=True)]
            report.emit(
                {
                    "case": "headline",
                    "system": system,
                    "method": f"{method} {baselines[method][2](setting)}",
                    "against": stepping,
                    "variants": n,
                    "t1": t1,
                    "s_per_variant": float(np.median(per)),
                    "s_per_variant_rounds": per,
                    "speedup_of_ours": float(np.median(ratios)),
                    "speedup_range": [min(ratios), max(ratios)],
                    "spread": f"{min(ratios):.3g}-{max(ratios):.3g}",
                }
            )

    samples = 1 if args.quick else 3
    scipy_times = {}
    for stepping, error in errors.items() if scipy_errors else ():
        good = [r for r, (e, _) in scipy_errors.items() if e <= error]
        rtol = max(good) if good else min(scipy_errors)
        if rtol not in scipy_times:
            scipy_times[rtol] = [scipy_errors[rtol][1]] + [
                scipy_run(*p, t1, rtol)[0] for p in gains(samples)[1:]
            ]
        per = scipy_times[rtol]
        ours_per = float(np.median(times[("ours", stepping)]))
        report.emit(
            {
                "case": "headline",
                "method": f"scipy RK45 rtol={rtol:g} (plain loop, 1 core)",
                "against": stepping,
                "variants": len(per),
                "t1": t1,
                "s_per_variant": float(np.mean(per)),
                "s_per_variant_samples": per,
                "speedup_of_ours": float(np.mean(per)) / ours_per,
                "speedup_range": [min(per) / ours_per, max(per) / ours_per],
                "spread": f"{min(per) / ours_per:.3g}-{max(per) / ours_per:.3g}",
            }
        )


def main():
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--only", choices=["scan", "vessel_scan", "headline", "vessel"], default=None)
    p.add_argument("--rounds", type=int, default=5, help="interleaved rounds of the headline")
    args = p.parse_args()
    report = Reporter("throughput", args)
    if args.only in (None, "scan"):
        scan(report, args)
    if args.only in (None, "vessel_scan"):
        vessel_scan(report, args)
    if args.only in (None, "headline"):
        headline(report, args, "arm")
    if args.only in (None, "vessel"):
        headline(report, args, "vessel")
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
            "devices",
            "batch",
            "t1",
            "metrics",
            "compile_s",
            "ms_per_variant",
            "times_largest",
            "variants_per_s",
            "steps",
            "events",
            "rhs_evals_per_s",
        ],
        "Throughput against batch size (vessel with the observer, tsit5 rtol=1e-8, lockstep)",
        cases={"vessel_scan"},
    )
    report.table(
        [
            "case",
            "system",
            "method",
            "against",
            "variants",
            "t1",
            "s_per_variant",
            "weights_rel_error",
            "speedup_of_ours",
            "spread",
        ],
        "Headline: per-variant time at equal accuracy of the final weights",
        cases={"headline", "scipy_accuracy", "baseline_accuracy", "headline_setting"},
    )


if __name__ == "__main__":
    main()
