"""Validate the compiled adaptive baselines against the fixed-step numba RK4 and the JAX engine.

The baselines: `_numba_adaptive.py` (numba Dormand-Prince 5(4), `prange` over the variants)
and `_cyrk_loops.py` (CyRK's solvers driving the same numba right-hand sides).

1. The Dormand-Prince coefficients of `_numba_adaptive.py` equal SciPy's `RK45` ones.
2. Arm (RISE), `--arm-variants` (ks, beta) pairs (the thesis's (210, 5), then throughput.py's
   `gains` grid, ks in 180..240, beta in 4..6) over `--arm-t1` s (35 by default): final
   critic and actor weights, RMSE (3.44) and E_T (3.45) of each baseline at rtol = atol in
   `--tols` and of the numba RK4 at dt = `--rk4-dt`, against the JAX engine's Dopri8 at
   rtol = atol = 1e-11 (one variant per call, on its own steps), with the steps and
   right-hand sides per variant.
3. Vessel with the NDO over `--vessel-t1` s (5 by default), and with kc = 5 over 3 s, where
   covariance resets fire: the same.
4. Agreement: at the tightest tolerance each baseline's weights error is within `--agree`
   times the RK4 loop's (at `--rk4-dt`) or `--floor`, whichever is larger, on every arm
   variant and vessel case: the adaptive baselines reach the reference as closely as the
   already validated RK4 loop does (check_numba_baseline.py), the limit being the RISE sgn
   chatter that no solver here locates.

Errors are throughput.py's headline measure, `max_i |W_i - W_ref_i| / max_i |W_ref_i|` over the
concatenated critic and actor weights, and relative errors of RMSE and E_T. A Dopri8
reference of the 35 s arm takes minutes per variant; `--cache FILE` keeps the references
(JSON, keyed by case, horizon and variant) for later runs.

Run: `python benchmarks/check_adaptive_baselines.py [--only arm|vessel] [--cache refs.json]`.
"""

import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import _numba_adaptive as na  # noqa: E402
import _numba_loops as nl  # noqa: E402
import numba  # noqa: E402
import numpy as np  # noqa: E402
from _common import CONFIGS  # noqa: E402
from throughput import (  # noqa: E402  (sets up JAX with one host device per core)
    gain_axes,
    gains,
    identical_axes,
    jax,
    rel,
    study,
    weights,
)

from robust_adp.app import sweep_dataset as sweep  # noqa: E402
from robust_adp.app.config import load_config  # noqa: E402

try:
    import _cyrk_loops as cl
except ImportError as error:  # CyRK not installed
    cl = None
    CYRK_MISSING = str(error)

REFERENCE_RTOL = 1e-11


def check_coefficients():
    """The tableau, error weights and dense-output matrix against SciPy's RK45."""
    from scipy.integrate._ivp.rk import RK45

    a = np.zeros((6, 5))
    a[1, 0] = na.A21
    a[2, :2] = na.A31, na.A32
    a[3, :3] = na.A41, na.A42, na.A43
    a[4, :4] = na.A51, na.A52, na.A53, na.A54
    a[5, :5] = na.A61, na.A62, na.A63, na.A64, na.A65
    b = np.array([na.B1, 0.0, na.B3, na.B4, na.B5, na.B6])
    c = np.array([0.0, na.C2, na.C3, na.C4, na.C5, 1.0])
    e = np.array([na.E1, 0.0, na.E3, na.E4, na.E5, na.E6, na.E7])
    for name, mine, theirs in (
        ("A", a, RK45.A),
        ("B", b, RK45.B),
        ("C", c, RK45.C),
        ("E", e, RK45.E),
        ("P", na.P, RK45.P),
    ):
        assert np.allclose(mine, theirs, rtol=1e-15, atol=1e-16), f"{name} differs from RK45"
    assert na.SAFETY == 0.9 and na.MIN_FACTOR == 0.2 and na.MAX_FACTOR == 10.0


def _dopri8(cfg, axes):
    """The JAX engine's run of the one variant `axes` describe, on one device."""
    out = sweep(
        cfg.loop,
        axes,
        sim=cfg.sim,
        metrics=cfg.metrics,
        chunk_size=1,
        devices=[jax.local_devices()[0]],
        stepping="independent",
    )
    w = weights(out, 0)
    if not np.all(np.isfinite(w)):
        raise SystemExit("the Dopri8 reference run failed; no accuracy to compare at")
    return dict(
        w=[float(x) for x in w],
        rmse=float(out["rmse"].values[0]),
        energy=float(out["energy"].values[0]),
        steps=int(out["num_steps"].values[0]),
    )


class References:
    """Dopri8 rtol = atol = 1e-11 references, computed on demand and kept in `path` if given."""

    def __init__(self, path):
        self.path = path
        self.table = json.loads(path.read_text()) if path is not None and path.exists() else {}

    def get(self, key, make):
        if key not in self.table:
            began = time.perf_counter()
            self.table[key] = dict(make(), wall_s=time.perf_counter() - began)
            if self.path is not None:
                self.path.write_text(json.dumps(self.table, indent=1))
        ref = dict(self.table[key])
        ref["w"] = np.asarray(ref["w"])
        return ref


def _weights_of(state, critic, actor):
    return np.concatenate([state[critic], state[actor]])


def _errors(run, refs, critic, actor):
    rows = []
    for k, ref in enumerate(refs):
        if not run["ok"][k]:
            rows.append(dict(w=np.inf, rmse=np.inf, energy=np.inf))
            continue
        w = _weights_of(run["final_state"][k], critic, actor)
        rows.append(
            dict(
                w=rel(w, ref["w"]),
                rmse=abs(run["rmse"][k] / ref["rmse"] - 1),
                energy=abs(run["energy"][k] / ref["energy"] - 1),
            )
        )
    return rows


def _print(label, wall, errs, run=None):
    """One row: the weights error of each variant, the worst RMSE and E_T errors, the work."""
    text = "  ".join(f"{e['w']:.2e}" for e in errs)
    rmse = max(e["rmse"] for e in errs)
    energy = max(e["energy"] for e in errs)
    print(f"  {label:<24} {wall:6.2f} s  weights {text}  rmse <= {rmse:.1e}  E_T <= {energy:.1e}")
    if run is not None:
        per = "  ".join(
            f"{a}/{r}/{f}"
            for a, r, f in zip(
                run["num_accepted"], run["num_rejected"], run["num_rhs"], strict=True
            )
        )
        samples = int(run["num_rhs_samples"][0])
        line = f"  {'':<24} accepted/rejected/rhs per variant: {per} (rhs incl. {samples} samples)"
        if np.any(run["num_resets"]):
            line += f", resets {[int(r) for r in run['num_resets']]}"
        print(line)
    return [e["w"] for e in errs]


def _case(kind, params, t1, refs, critic, actor, args):
    """RK4 and every baseline on one case; returns (RK4 errors, {label: (tol, errors)})."""
    fixed = nl.arm_batch if kind == "arm" else nl.vessel_batch
    began = time.perf_counter()
    run = fixed(params, t1, args.rk4_dt)
    rk4 = _print(
        f"numba rk4 dt={args.rk4_dt:g}",
        time.perf_counter() - began,
        _errors(run, refs, critic, actor),
    )
    if kind == "vessel" and np.any(run["num_resets"]):
        print(f"  {'':<24} resets {[int(r) for r in run['num_resets']]}")

    solvers = [
        ("numba dopri5", na.arm_batch_adaptive if kind == "arm" else na.vessel_batch_adaptive, {})
    ]
    if cl is not None:
        fn = cl.arm_batch_cyrk if kind == "arm" else cl.vessel_batch_cyrk
        solvers += [(f"CyRK {m}", fn, {"method": m}) for m in args.methods]
    else:
        print(f"  CyRK skipped: {CYRK_MISSING}")
    rows = {}
    for name, fn, options in solvers:
        for tol in args.tols:
            began = time.perf_counter()
            run = fn(params, t1, tol, tol, **options)
            label = f"{name} tol={tol:g}"
            errs = _errors(run, refs, critic, actor)
            rows[label] = (tol, _print(label, time.perf_counter() - began, errs, run))
    return rk4, rows


def check_arm(args, references):
    pairs = [(210.0, 5.0)] + [(float(k), float(b)) for k, b in gains(args.arm_variants - 1)]
    t1 = args.arm_t1
    refs = [
        references.get(
            f"arm rise t1={t1:g} ks={ks:g} beta={b:g}",
            lambda ks=ks, b=b: _dopri8(
                study(t1, REFERENCE_RTOL, solver="dopri8"), gain_axes([(ks, b)])
            ),
        )
        for ks, b in pairs
    ]
    print(
        f"arm RISE, {t1:g} s, (ks, beta) = {pairs}: reference JAX dopri8 rtol=1e-11, "
        f"{[r['steps'] for r in refs]} steps, {[round(r['wall_s'], 1) for r in refs]} s"
    )
    params = [nl.arm_params(ks=(ks, ks), beta=b) for ks, b in pairs]
    return {"arm": _case("arm", params, t1, refs, slice(10, 18), slice(18, 26), args)}


def _vessel_config(t1, rtol, extra=()):
    sets = [f"sim.t1={t1}", "sim.solver='dopri8'", f"sim.rtol={rtol}", f"sim.atol={rtol}"]
    return load_config(CONFIGS / "vessel_ndo.toml", sets + list(extra))


def check_vessel(args, references):
    cases = [
        ("vessel NDO", args.vessel_t1, {}, ()),
        ("vessel NDO kc=5 (resets)", 3.0, {"kc": 5.0}, ("learner.kc=5.0",)),
    ]
    out = {}
    for label, t1, overrides, sets in cases:

        def make(t1=t1, sets=sets):
            cfg = _vessel_config(t1, REFERENCE_RTOL, sets)
            return _dopri8(cfg, identical_axes(cfg, 1))

        ref = references.get(f"{label} t1={t1:g}", make)
        print(
            f"{label}, {t1:g} s: reference JAX dopri8 rtol=1e-11, {ref['steps']} steps, "
            f"{ref['wall_s']:.1f} s"
        )
        params = [nl.vessel_params(ndo=True, **overrides)]
        out[label] = _case("vessel", params, t1, [ref], slice(9, 21), slice(21, 33), args)
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=["arm", "vessel"], default=None)
    parser.add_argument("--tols", type=float, nargs="+", default=[1e-6, 1e-8, 1e-10])
    parser.add_argument("--methods", nargs="+", default=["RK45", "DOP853"], help="CyRK methods")
    parser.add_argument("--arm-variants", type=int, default=3)
    parser.add_argument("--arm-t1", type=float, default=35.0)
    parser.add_argument("--vessel-t1", type=float, default=5.0)
    parser.add_argument("--rk4-dt", type=float, default=6.25e-5)
    parser.add_argument("--agree", type=float, default=3.0, help="factor on the RK4 error")
    parser.add_argument("--floor", type=float, default=1e-6, help="weights error always allowed")
    parser.add_argument("--cache", type=Path, default=None, help="JSON file of the references")
    args = parser.parse_args()

    version = cl.CYRK_VERSION if cl is not None else "not installed"
    print(f"numba {numba.__version__}, {numba.config.NUMBA_NUM_THREADS} threads, CyRK {version}")
    check_coefficients()
    print("Dormand-Prince coefficients: equal to SciPy's RK45")
    began = time.perf_counter()
    na.warmup()
    nl.warmup()
    if cl is not None:
        cl.warmup()
    print(f"compile (warmup of the numba kernels): {time.perf_counter() - began:.1f} s")

    references = References(args.cache)
    cases = {}
    if args.only != "vessel":
        cases.update(check_arm(args, references))
    if args.only != "arm":
        cases.update(check_vessel(args, references))

    tight = min(args.tols)
    failed = []
    for case, (rk4, rows) in cases.items():
        bounds = [max(args.agree * e, args.floor) for e in rk4]
        for label, (tol, errs) in rows.items():
            if tol != tight:
                continue
            for k, (e, bound) in enumerate(zip(errs, bounds, strict=True)):
                if not e <= bound:
                    failed.append(f"{case}, variant {k}: {label} {e:.2e} > {bound:.2e}")
    if failed:
        raise SystemExit(
            "weights further from Dopri8 1e-11 than allowed:\n  " + "\n  ".join(failed)
        )
    print(
        f"at tol={tight:g} every baseline's weights error is within max({args.agree:g} x RK4's, "
        f"{args.floor:g}) on every variant"
    )


if __name__ == "__main__":
    main()
