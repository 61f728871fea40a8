"""Validate the numba RK4 baseline (`_numba_loops.py`) against the SciPy reference.

1. The defaults equal `tests/scipy_reference.py`'s, and the numba right-hand sides equal the
   reference's `_arm_signals`/`_vessel_signals` to rounding at random states.
2. Final state, critic and actor weights, RMSE (3.44) and E_T (3.45) against a tight reference
   (DOP853, rtol = atol = 1e-12 by default) at a few steps: the arm over 2 s (RISE, TV-RISE),
   the vessel over 3 s (without and with the NDO), and a vessel case whose covariance resets
   fire (kc = 5), where the end-of-step reset costs an order of convergence.
3. The largest dt in {1e-3, 5e-4, 2.5e-4, 1e-4, 5e-5} (then 2.5e-5, 1e-5) for which the
   critic and actor weights are within 1e-6 of the reference (arm and vessel cases), and the
   wall time per variant of a batch of 64 identical arm variants over 2 s at the arm's dt (and
   at 1e-4) on all cores, after warmup.

Weight errors are norm-wise, `max_i |W_i - W_ref_i| / max_i |W_ref_i|`, per weight vector.

Run: `python benchmarks/check_numba_baseline.py [--rtol 1e-12] [--variants 64]`.
"""

import argparse
import json
import os
import platform
import sys
import time

import numba
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import _numba_loops as nl  # noqa: E402

from tests import scipy_reference as ref  # noqa: E402

SEARCH_DTS = (1e-3, 5e-4, 2.5e-4, 1e-4, 5e-5)
FALLBACK_DTS = (2.5e-5, 1e-5)
WEIGHT_TOL = 1e-6


def _same(a, b):
    if a is None or b is None or isinstance(a, str) or isinstance(b, str):
        return a == b
    return np.array_equal(np.asarray(a, dtype=float), np.asarray(b, dtype=float))


def check_defaults():
    for mine, theirs, what in (
        (nl.ARM_DEFAULTS, ref.ARM_DEFAULTS, "arm"),
        (nl.VESSEL_DEFAULTS, ref.VESSEL_DEFAULTS, "vessel"),
    ):
        assert set(mine) == set(theirs), f"{what}: option names differ"
        bad = [k for k in mine if not _same(mine[k], theirs[k])]
        assert not bad, f"{what}: defaults differ for {bad}"


def _rel(x, y, scale):
    return float(np.max(np.abs(x - y) / scale))


def check_right_hand_sides(trials=20, seed=0):
    """Largest |dy_numba - dy_ref| / (1 + |dy_ref|) (and the same for tau) at random states."""
    rng = np.random.default_rng(seed)
    worst = {}
    for ctrl in ("rise", "tv_rise"):
        for arg in ("integral", "s"):
            p = dict(ref.ARM_DEFAULTS, controller=ctrl, alpha_argument=arg)
            a1 = ref._arm_a1(p)
            y0, s0 = ref.arm_initial_state(p)
            packed = nl._pack(
                [nl.arm_params(controller=ctrl, alpha_argument=arg)],
                nl._ARM_SPEC,
                nl._ARM_OFFSETS,
                nl._ARM_NPARAM,
                "arm",
            )[0]
            y_init = np.empty(nl.ARM_NSTATE)
            nl._arm_init(packed, y_init)
            assert np.array_equal(y_init, y0), "arm initial state differs"
            ri, eps0 = nl._arm_setup(packed, y_init)
            err = 0.0
            for _ in range(trials):
                y = y0 + rng.normal(scale=0.5, size=y0.shape)
                t = rng.uniform(0.0, 2.0)
                sig = ref._arm_signals(t, y, s0, a1, p)
                dref = np.concatenate(
                    [y[2:4], sig["ddq"], sig["dqr"], sig["drho"], sig["s"]]
                    + [sig["dWc"], sig["dWa"], sig["dlam"].ravel()]
                )
                dy = np.empty(nl.ARM_NSTATE)
                tau = nl._arm_rhs(t, y, packed, ri, eps0, True, dy, np.empty(nl._ARM_WORK))
                err = max(err, _rel(dy, dref, 1 + np.abs(dref)))
                err = max(err, _rel(np.array(tau), sig["tau"], 1 + np.abs(sig["tau"])))
            worst[f"arm {ctrl} alpha({arg})"] = err
    for ndo in (False, True):
        p = dict(ref.VESSEL_DEFAULTS, ndo=ndo)
        y0 = ref.vessel_initial_state(p)
        packed = nl._pack(
            [nl.vessel_params(ndo=ndo)],
            nl._VESSEL_SPEC,
            nl._VESSEL_OFFSETS,
            nl._VESSEL_NPARAM,
            "vessel",
        )[0]
        y_init = np.empty(nl.VESSEL_NSTATE)
        nl._vessel_init(packed, y_init)
        assert np.allclose(y_init, y0, rtol=1e-15, atol=1e-12), "vessel initial state differs"
        ri = np.empty(9)
        nl._inverse3(packed, nl._V_R, ri)
        err = 0.0
        for _ in range(trials):
            y = y0 + rng.normal(scale=0.5, size=y0.shape)
            t = rng.uniform(0.0, 3.0)
            sig = ref._vessel_signals(t, y, p)
            dref = np.concatenate(
                [sig["eta_dot"], sig["nu_dot"], sig["eta_d_dot"], sig["dWc"], sig["dWa"]]
                + [sig["dlam"].ravel(), sig["dy"]]
            )
            dy = np.empty(nl.VESSEL_NSTATE)
            tau = nl._vessel_rhs(t, y, packed, ri, dy, np.empty(nl._VESSEL_WORK))
            err = max(err, _rel(dy, dref, 1 + np.abs(dref)))
            err = max(err, _rel(np.array(tau), sig["tau"], 1 + np.abs(sig["tau"])))
        worst[f"vessel ndo={ndo}"] = err
    return worst


def _reference(kind, t1, rtol, **overrides):
    t_eval = np.arange(round(t1 / nl.SAMPLE_DT) + 1) * nl.SAMPLE_DT
    if kind == "arm":
        run = ref.arm_closed_loop(t_eval, rtol=rtol, atol=rtol, **overrides)
        slices, error = ref.ARM_SLICES, run["e1"]
        critic, actor = slice(10, 18), slice(18, 26)
    else:
        run = ref.vessel_closed_loop(t_eval, method="DOP853", rtol=rtol, atol=rtol, **overrides)
        slices, error = ref.VESSEL_SLICES, run["e_eta"]
        critic, actor = slice(9, 21), slice(21, 33)
    state = np.concatenate([np.reshape(run[k][-1], -1) for k in slices])
    return dict(
        state=state,
        critic=critic,
        actor=actor,
        rmse=ref._rmse(error),
        energy=float(np.sum(np.abs(run["tau"]))),
        resets=len(run.get("reset_times", ())),
        wall_s=run["wall_s"],
        nfev=run["nfev"],
    )


def _errors(run, reference, v=0):
    y, y_ref = run["final_state"][v], reference["state"]
    out = {}
    for name in ("critic", "actor"):
        sl = reference[name]
        out[name] = float(np.max(np.abs(y[sl] - y_ref[sl])) / np.max(np.abs(y_ref[sl])))
    out["state"] = _rel(y, y_ref, 1 + np.abs(y_ref))
    out["rmse"] = abs(run["rmse"][v] / reference["rmse"] - 1)
    out["energy"] = abs(run["energy"][v] / reference["energy"] - 1)
    return out


def _batch(kind, params, t1, dt):
    fn = nl.arm_batch if kind == "arm" else nl.vessel_batch
    return fn(params, t1, dt)


def _line(label, dt, err, extra=""):
    print(
        f"  {label:<26} dt={dt:<8g} critic {err['critic']:.2e}  actor {err['actor']:.2e}  "
        f"state {err['state']:.2e}  rmse {err['rmse']:.2e}  E_T {err['energy']:.2e}{extra}"
    )


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rtol", type=float, default=1e-12, help="reference rtol = atol")
    parser.add_argument("--variants", type=int, default=64, help="batch size of the timing")
    args = parser.parse_args()

    print(
        f"numba {numba.__version__}, {numba.config.NUMBA_NUM_THREADS} threads, "
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cpus"
    )
    compile_s = nl.warmup()
    print(f"compile (warmup, both loops): {compile_s:.1f} s")

    check_defaults()
    print("defaults: identical to tests/scipy_reference.py")
    print("right-hand sides at random states, max |d - d_ref| / (1 + |d_ref|):")
    for name, err in check_right_hand_sides().items():
        print(f"  {name:<30} {err:.1e}")
        assert err < 1e-9, f"{name}: right-hand side differs from the reference"

    cases = [
        ("arm", "arm rise", 2.0, dict(controller="rise"), (1e-4, 5e-5, 2.5e-5)),
        ("arm", "arm tv_rise", 2.0, dict(controller="tv_rise"), (1e-4, 5e-5, 2.5e-5)),
        ("vessel", "vessel no NDO", 3.0, dict(ndo=False), (2.5e-4, 1e-4, 5e-5)),
        ("vessel", "vessel NDO", 3.0, dict(ndo=True), (2.5e-4, 1e-4, 5e-5)),
        (
            "vessel",
            "vessel NDO kc=5 (resets)",
            3.0,
            dict(ndo=True, kc=5.0),
            (1e-4, 5e-5, 2.5e-5, 1e-5),
        ),
    ]
    summary = {"compile_s": compile_s, "cases": {}}
    references = {}
    print(f"final-state errors against the reference (DOP853, rtol = atol = {args.rtol:g}):")
    for kind, label, t1, overrides, dts in cases:
        reference = _reference(kind, t1, args.rtol, **overrides)
        references[label] = reference
        print(
            f" {label}: reference {reference['wall_s']:.1f} s, {reference['nfev']} evaluations, "
            f"{reference['resets']} resets"
        )
        params = nl.arm_params(**overrides) if kind == "arm" else nl.vessel_params(**overrides)
        rows = {}
        for dt in dts:
            run = _batch(kind, [params], t1, dt)
            assert run["ok"][0], f"{label}: not finite at dt={dt:g}"
            err = _errors(run, reference)
            extra = f"  resets {run['num_resets'][0]}" if kind == "vessel" else ""
            _line(label, dt, err, extra)
            rows[f"{dt:g}"] = err
        for a, b in zip(dts, dts[1:], strict=False):
            ea = max(rows[f"{a:g}"]["critic"], rows[f"{a:g}"]["actor"])
            eb = max(rows[f"{b:g}"]["critic"], rows[f"{b:g}"]["actor"])
            print(f"    observed order {a:g} -> {b:g}: {np.log(ea / eb) / np.log(a / b):.2f}")
        summary["cases"][label] = rows

    print(f"largest dt with critic and actor weights within {WEIGHT_TOL:g} of the reference:")
    chosen = {}
    for kind, label, t1, overrides, _ in cases[:4]:
        params = nl.arm_params(**overrides) if kind == "arm" else nl.vessel_params(**overrides)
        found = None
        for dt in SEARCH_DTS + FALLBACK_DTS:
            err = _errors(_batch(kind, [params], t1, dt), references[label])
            worst = max(err["critic"], err["actor"])
            print(f"  {label:<14} dt={dt:<8g} weights {worst:.2e}")
            if worst <= WEIGHT_TOL:
                found = dt
                break
        if found is None:
            print(f"  {label}: no dt down to {FALLBACK_DTS[-1]:g} passed")
            continue
        note = "" if found in SEARCH_DTS else " (none in the search set passed; first fallback)"
        print(f"  {label}: dt = {found:g}{note}")
        chosen[label] = found

    print(f"time per variant, {args.variants} identical arm variants over 2 s, all cores:")
    timing = {}
    runs = {(label.split()[1], dt) for label, dt in chosen.items() if label.startswith("arm")}
    for ctrl, dt in sorted(runs | {("rise", 1e-4), ("tv_rise", 1e-4)}):
        batch = [nl.arm_params(controller=ctrl)] * args.variants
        best = np.inf
        for _ in range(3):
            start = time.perf_counter()
            run = nl.arm_batch(batch, 2.0, dt)
            best = min(best, time.perf_counter() - start)
        assert run["ok"].all()
        evaluations = args.variants * (4 * round(2.0 / dt) + 1)
        per_variant = best / args.variants
        print(
            f"  {ctrl:<8} dt={dt:<8g} batch {best:.3f} s, {1e3 * per_variant:.2f} ms per variant, "
            f"{evaluations / best / 1e6:.2f} M right-hand sides per s"
        )
        timing[f"{ctrl} dt={dt:g}"] = {"batch_s": best, "per_variant_s": per_variant}
    summary["dt_for_weights_1e-6"] = chosen
    summary["timing"] = timing
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
