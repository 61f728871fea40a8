"""Work-precision: error of the final learned weights and of the RMSE against a tight
reference, versus time per variant, for our solver choices and the baselines (plain SciPy,
numba fixed-step RK4, and the compiled adaptive numba Dormand-Prince 5(4) and CyRK Tsit5), on
the arm (RISE) and on the vessel with the NDO.

    python benchmarks/work_precision.py [--quick] [--only arm|vessel] [--jsonl results.jsonl]

The reference is our Dopri8 at rtol = atol = 1e-12; the SciPy implementation at DOP853 1e-12
is reported against it too (how far two independent implementations agree). Batched times are
per variant in a batch of identical variants over all devices (numba and CyRK: all cores):
64, except 16 for ours and numba RK4 on the vessel.
"""

import functools
import time

import numpy as np
from _common import CONFIGS, Reporter, parser, steady
from throughput import identical_axes, jax, ref, rel, run_batch, weights  # sets up JAX

from robust_adp.app.config import load_config

try:
    import _numba_loops as nb
except ImportError:
    nb = None
try:
    import _numba_adaptive as nba
except ImportError:
    nba = None
try:
    import _cyrk_loops as cy
except ImportError:
    cy = None


def config(name, t1, solver, rtol=None, dt=None):
    sets = [f"sim.t1={t1}", f"sim.solver='{solver}'"]
    if dt is None:
        sets += [f"sim.rtol={rtol}", f"sim.atol={rtol}"]
    else:
        sets += ["sim.adaptive=false", f"sim.dt={dt}", "sim.max_steps=4000000"]
    return load_config(CONFIGS / f"{name}.toml", sets)


def ours(report, study, name, t1, w_ref, rmse_ref, solver, rtol=None, dt=None, batch=64):
    cfg = config(name, t1, solver, rtol, dt)
    devices = jax.local_devices()
    _, single, out = run_batch(cfg, identical_axes(cfg, 1), [devices[0]], 2)
    row = {
        "case": "work_precision",
        "study": study,
        "method": f"robust-adp {solver} " + (f"rtol={rtol:g}" if dt is None else f"dt={dt:g}"),
        "t1": t1,
        "s_single": single,
    }
    if w_ref is not None:  # None: this run is the reference
        row["weights_rel_error"] = rel(weights(out), w_ref)
        row["rmse_rel_error"] = abs(float(out["rmse"][0]) - rmse_ref) / rmse_ref
    if batch:
        _, wall, _ = run_batch(cfg, identical_axes(cfg, batch), devices, 2)
        row["s_per_variant_batched"] = wall / batch
    report.emit(row)
    return out


def scipy_case(report, study, t1, w_ref, rmse_ref, rtol, method):
    """One SciPy run (arm: `arm_closed_loop`, vessel: `vessel_closed_loop` with the NDO),
    timed with its metrics."""
    t_eval = np.round(np.arange(0, t1 + 5e-4, 1e-3), 10)
    began = time.perf_counter()
    if study == "arm":
        out = ref.arm_closed_loop(t_eval, method=method, rtol=rtol, atol=rtol)
        error = out["e1"]
    else:
        out = ref.vessel_closed_loop(t_eval, method=method, rtol=rtol, atol=rtol, ndo=True)
        error = out["e_eta"]
    rmse = float(np.sqrt(np.mean(np.sum(error**2, axis=1))))
    wall = time.perf_counter() - began
    w = np.concatenate([out["Wc"][-1], out["Wa"][-1]])
    report.emit(
        {
            "case": "work_precision",
            "study": study,
            "method": f"scipy {method} rtol={rtol:g}",
            "t1": t1,
            "weights_rel_error": rel(w, w_ref),
            "rmse_rel_error": abs(rmse - rmse_ref) / rmse_ref,
            "s_single": wall,
            "s_per_variant_batched": wall,
        }
    )


def numba_case(report, study, t1, w_ref, rmse_ref, dt, batch=64):
    if study == "arm":
        params, run, sl = nb.arm_params(), nb.arm_batch, ref.ARM_SLICES
    else:
        params, run, sl = nb.vessel_params(ndo=True), nb.vessel_batch, ref.VESSEL_SLICES
    began = time.perf_counter()
    one = run([params], t1, dt)
    single = time.perf_counter() - began
    wall, _ = steady(lambda: run([params] * batch, t1, dt), 1)
    w = one["final_state"][0][sl["Wc"].start : sl["Wa"].stop]
    report.emit(
        {
            "case": "work_precision",
            "study": study,
            "method": f"numba rk4 dt={dt:g}",
            "t1": t1,
            "weights_rel_error": rel(w, w_ref) if one["ok"][0] else float("inf"),
            "rmse_rel_error": abs(float(one["rmse"][0]) - rmse_ref) / rmse_ref,
            "s_single": single,
            "s_per_variant_batched": wall / batch,
        }
    )


def adaptive_case(report, study, t1, w_ref, rmse_ref, method, tol, batch=64):
    """A compiled adaptive baseline (`"dp5"`: numba Dormand-Prince 5(4); `"cyrk"`: CyRK's
    Tsit5) at rtol = atol = `tol`."""
    if method == "dp5":
        run = nba.arm_batch_adaptive if study == "arm" else nba.vessel_batch_adaptive
        label = f"numba dopri5 rtol={tol:g}"
    else:
        cyrk_batch = cy.arm_batch_cyrk if study == "arm" else cy.vessel_batch_cyrk
        run = functools.partial(cyrk_batch, method="Tsit5")
        label = f"cyrk {cy.CYRK_VERSION} tsit5 rtol={tol:g}"
    params = nb.arm_params() if study == "arm" else nb.vessel_params(ndo=True)
    sl = ref.ARM_SLICES if study == "arm" else ref.VESSEL_SLICES
    began = time.perf_counter()
    one = run([params], t1, tol, tol)
    single = time.perf_counter() - began
    wall, _ = steady(lambda: run([params] * batch, t1, tol, tol), 1)
    w = one["final_state"][0][sl["Wc"].start : sl["Wa"].stop]
    report.emit(
        {
            "case": "work_precision",
            "study": study,
            "method": label,
            "t1": t1,
            "weights_rel_error": rel(w, w_ref) if one["ok"][0] else float("inf"),
            "rmse_rel_error": abs(float(one["rmse"][0]) - rmse_ref) / rmse_ref,
            "s_single": single,
            "s_per_variant_batched": wall / batch,
            "rhs_evals": float(one["num_rhs"][0]),
        }
    )


def adaptive_baselines(report, study, t1, w_ref, rmse_ref, tolerances, batch=64):
    for method, module in (("dp5", nba), ("cyrk", cy)):
        if module is not None and nb is not None:
            for tol in tolerances:
                adaptive_case(report, study, t1, w_ref, rmse_ref, method, tol, batch)


def arm(report, args):
    t1 = 1.0 if args.quick else 10.0
    reference = ours(report, "arm", "arm_rise", t1, None, 1.0, "dopri8", 1e-12, batch=0)
    w_ref, rmse_ref = weights(reference), float(reference["rmse"][0])
    report.rows.pop()
    tolerances = [1e-6, 1e-8] if args.quick else [1e-5, 1e-6, 1e-7, 1e-8, 1e-9]
    for rtol in tolerances:
        ours(report, "arm", "arm_rise", t1, w_ref, rmse_ref, "tsit5", rtol)
    if not args.quick:
        for rtol in (1e-7, 1e-9):
            ours(report, "arm", "arm_rise", t1, w_ref, rmse_ref, "dopri8", rtol)
        ours(report, "arm", "arm_rise", t1, w_ref, rmse_ref, "bosh3", 1e-7)
    for rtol in [1e-6] if args.quick else [1e-6, 1e-7, 1e-8]:
        scipy_case(report, "arm", t1, w_ref, rmse_ref, rtol, "RK45")
    if not args.quick:
        scipy_case(report, "arm", t1, w_ref, rmse_ref, 1e-12, "DOP853")
    if nb is not None:
        for dt in [2.5e-4] if args.quick else [2.5e-4, 1.25e-4, 6.25e-5, 3.125e-5]:
            numba_case(report, "arm", t1, w_ref, rmse_ref, dt)
    adaptive_baselines(
        report, "arm", t1, w_ref, rmse_ref, [1e-6] if args.quick else [1e-5, 1e-6, 1e-7, 1e-8]
    )


def vessel(report, args):
    t1 = 0.5 if args.quick else 5.0
    reference = ours(report, "vessel_ndo", "vessel_ndo", t1, None, 1.0, "dopri8", 1e-12, batch=0)
    w_ref, rmse_ref = weights(reference), float(reference["rmse"][0])
    report.rows.pop()
    for rtol in [1e-6] if args.quick else [1e-6, 1e-7, 1e-8, 1e-9]:
        ours(report, "vessel_ndo", "vessel_ndo", t1, w_ref, rmse_ref, "tsit5", rtol, batch=16)
    if not args.quick:
        ours(report, "vessel_ndo", "vessel_ndo", t1, w_ref, rmse_ref, "kvaerno5", 1e-8, batch=0)
    for rtol in [1e-6] if args.quick else [1e-6, 1e-8]:
        scipy_case(report, "vessel_ndo", t1, w_ref, rmse_ref, rtol, "Radau")
    if nb is not None:
        for dt in [1e-3] if args.quick else [1e-3, 5e-4, 2.5e-4]:
            numba_case(report, "vessel_ndo", t1, w_ref, rmse_ref, dt, batch=16)
    adaptive_baselines(
        report,
        "vessel_ndo",
        t1,
        w_ref,
        rmse_ref,
        [1e-6] if args.quick else [1e-6, 1e-7, 1e-8, 1e-9],
        batch=16,
    )


def main():
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--only", choices=["arm", "vessel"], default=None, help="one study only")
    args = p.parse_args()
    report = Reporter("work_precision", args)
    if nb is not None:
        report.emit({"case": "numba_compile", "seconds": nb.warmup()})
    for module in (nba, cy):
        if module is not None:
            report.emit({"case": "compile", "what": module.__name__, "seconds": module.warmup()})
    if args.only != "vessel":
        arm(report, args)
    if args.only != "arm":
        vessel(report, args)
    report.table(
        [
            "study",
            "method",
            "t1",
            "weights_rel_error",
            "rmse_rel_error",
            "s_single",
            "s_per_variant_batched",
        ],
        "Work-precision (reference: robust-adp dopri8 rtol=1e-12)",
        cases={"work_precision"},
    )


if __name__ == "__main__":
    main()
