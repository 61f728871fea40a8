"""Single-run latency of every shipped config (compile, run, total) from the API and the CLI,
and the compile time of each CLI entry point, first call and cached. The CLI keeps two caches
under `ROBUST_ADP_CACHE` (default ~/.cache/robust-adp/jax): JAX's persistent compilation
cache (compiled executables) and the traced solves, sweeps, tunings and metrics (`exported/`,
robust_adp/_export_cache.py), so a cached run neither traces nor compiles.

    python benchmarks/latency.py [--quick] [--jsonl results.jsonl]

"start_to_simulate_s" is the time from launching the CLI process to the moment the solve
starts (after imports, config validation, tracing, lowering and compiling or loading them
from the caches), from the `simulation_started_unix` the run writes to metrics.json. The CLI
processes run with Python's default bytecode caching (PYTHONDONTWRITEBYTECODE removed from
their environment), as on a user's machine: the first run writes robust_adp's .pyc files.
"""

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import ml_dtypes
from _common import CONFIGS, ROOT, Reporter, parser, setup_jax

SHIPPED = ["arm_rise", "arm_tv_rise", "arm_rise_printed", "arm_tv_rise_printed"]
SHIPPED += ["vessel_no_ndo", "vessel_ndo"]
CLI = [sys.executable, "-m", "robust_adp.cli"]


def api_case(report, name, overrides):
    jax = setup_jax()
    from robust_adp._run import run_config
    from robust_adp.config import load_config

    config = load_config(CONFIGS / f"{name}.toml", overrides)
    began = time.perf_counter()
    first = run_config(config)
    total = time.perf_counter() - began
    again = run_config(config)
    jax.clear_caches()
    report.emit(
        {
            "case": "api",
            "config": name,
            "t1": config.sim.t1,
            "compile_s": first.metrics["compile_time_s"],
            "run_s": again.metrics["wall_time_s"],
            "first_call_s": total,
        }
    )


def cli(args, cache, out):
    env = dict(os.environ, ROBUST_ADP_CACHE=str(cache))
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    launched = time.time()
    began = time.perf_counter()
    done = subprocess.run(
        [*CLI, *args, "--out", str(out)], env=env, capture_output=True, text=True, cwd=ROOT
    )
    wall = time.perf_counter() - began
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} failed: {done.stderr.strip()[-500:]}")
    return launched, wall


def cli_run_case(report, name, overrides, cache, tmp, repeats):
    """The first run of a config (whatever the cache already holds from earlier configs), then
    `repeats` cached runs, each a new process: min and range of the cached ones."""
    sets = [a for o in overrides for a in ("--set", o)]
    records = []
    for k in range(1 + repeats):
        out = tmp / f"{name}_{k}"
        launched, wall = cli(
            ["run", str(CONFIGS / f"{name}.toml"), *sets, "--no-figures", "--quiet"], cache, out
        )
        metrics = json.loads((out / "metrics.json").read_text())
        records.append(
            {
                "process_s": wall,
                "start_to_simulate_s": metrics["simulation_started_unix"] - launched,
                "compile_s": metrics["compile_time_s"],
                "run_s": metrics["simulate_time_s"],
                "traced_solve": metrics["executable_cache"]["solve"],
            }
        )
    report.emit({"case": "cli_run", "config": name, "cache": "first", **records[0]})
    cached = records[1:]
    best = min(cached, key=lambda r: r["start_to_simulate_s"])
    starts = [r["start_to_simulate_s"] for r in cached]
    report.emit(
        {
            "case": "cli_run",
            "config": name,
            "cache": f"cached (min of {len(cached)})",
            **best,
            "start_range_s": f"{min(starts):.2f}-{max(starts):.2f}",
            "repeats_start_s": starts,
        }
    )


def import_case(report, label, statement):
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    times = []
    for _ in range(3):
        began = time.perf_counter()
        subprocess.run([sys.executable, "-c", statement], check=True, env=env)
        times.append(time.perf_counter() - began)
    report.emit({"case": "import", "entry": label, "process_s": min(times), "repeats": times})


def cli_entry_case(report, entry, args, cache, tmp):
    for label in ("first", "cached"):
        _, wall = cli(args, cache, tmp / f"{entry}_{label}")
        report.emit({"case": "cli_entry", "entry": entry, "cache": label, "process_s": wall})


# A fresh process, set up as the command line sets itself up (two CPU devices, Equinox's checks
# as NaN, both caches under argv[1], none if empty), that runs a sweep twice or a tuning once
# and prints the compile time as JSON.
ENGINE = """
import json, sys, time
from robust_adp._jax_setup import configure_jax
configure_jax(cpu_devices=2, equinox_errors="nan", cache=sys.argv[1] or None)
kind, spec, out, *overrides = sys.argv[2:]
if kind == "sweep":
    from robust_adp.sweep._chunks import run_sweep
    def once(k):
        began = time.perf_counter()
        run_sweep(spec, f"{out}/{k}", overrides=overrides, echo=lambda *a: None)
        return time.perf_counter() - began
    first, again = once(0), once(1)
    print(json.dumps({"first_call_s": first, "run_s": again, "compile_s": first - again}))
else:
    from robust_adp.tune import run_tune
    report = run_tune(spec, out, overrides=overrides, iterations=2, echo=lambda *a: None)
    forward, gradient = report["forward_compile_seconds"], report["gradient_compile_seconds"]
    print(json.dumps({"compile_s": forward + gradient, "forward_compile_s": forward,
                      "gradient_compile_s": gradient}))
"""


def engine_compile_case(report, entry, kind, spec, overrides, tmp):
    """The compile time of a sweep (its first call less its second, same process) or of a
    tuning (its forward pass and gradient), in a fresh cache and then cached (new
    processes); each sweep and tuning in a cache directory of its own."""
    cache = tmp / f"cache-{kind}-{Path(spec).stem}"
    cache.mkdir(mode=0o700)
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    for label in ("first", "cached"):
        out = tmp / f"{kind}-{Path(spec).stem}-{label}"
        done = subprocess.run(
            [sys.executable, "-P", "-c", ENGINE, str(cache), kind, str(spec), str(out), *overrides],
            env=env,
            capture_output=True,
            text=True,
            cwd=ROOT,
        )
        if done.returncode != 0:
            raise RuntimeError(f"{entry} failed: {done.stderr.strip()[-500:]}")
        measured = json.loads(done.stdout.strip().splitlines()[-1])
        report.emit({"case": "engine_compile", "entry": entry, "cache": label, **measured})


def main():
    args = parser(__doc__.splitlines()[0]).parse_args()
    report = Reporter("latency", args)
    names = ["arm_rise"] if args.quick else SHIPPED
    overrides = ["sim.t1=2.0"] if args.quick else []
    for name in names:
        api_case(report, name, overrides)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cache = tmp / "jax-cache"
        for name in names:
            cli_run_case(report, name, overrides, cache, tmp, args.repeats)
        import_case(report, "python -c pass", "pass")
        import_case(report, f"import ml_dtypes ({ml_dtypes.__version__})", "import ml_dtypes")
        import_case(report, "import jax", "import jax")
        import_case(report, "import robust_adp._run", "import robust_adp, robust_adp._run")
        engines = [
            (
                "sweep arm_tv_rise_gains (t1=1, 256 variants, lockstep)",
                "sweep",
                ROOT / "sweeps" / "arm_tv_rise_gains.toml",
                ["sim.t1=1.0"],
            ),
            (
                "tune arm_rise_gains (t1=1, reverse mode)",
                "tune",
                CONFIGS / "tuning" / "arm_rise_gains.toml",
                ["sim.t1=1.0"],
            ),
        ]
        if not args.quick:
            engines.append(
                (
                    "sweep vessel_ndo_scale (t1=2, 16 variants, events)",
                    "sweep",
                    ROOT / "sweeps" / "vessel_ndo_scale.toml",
                    ["sim.t1=2.0"],
                )
            )
        for entry, kind, spec, overrides in engines:
            engine_compile_case(report, entry, kind, spec, overrides, tmp)
        if not args.quick:
            cli_entry_case(
                report,
                "sweep vessel_ndo_scale (t1=2, 16 variants)",
                ["sweep", str(ROOT / "sweeps" / "vessel_ndo_scale.toml"), "--set", "sim.t1=2.0"],
                cache,
                tmp,
            )
            cli_entry_case(
                report,
                "tune arm_rise_gains (t1=1, 2 iterations)",
                [
                    "tune",
                    str(CONFIGS / "tuning" / "arm_rise_gains.toml"),
                    "--set",
                    "sim.t1=1.0",
                    "--iterations",
                    "2",
                ],
                cache,
                tmp,
            )
    report.table(["config", "t1", "compile_s", "run_s", "first_call_s"], "API", cases={"api"})
    report.table(
        ["config", "cache", "traced_solve", "process_s", "start_to_simulate_s", "start_range_s"]
        + ["compile_s", "run_s"],
        "CLI `robust-adp run --no-figures --quiet`",
        cases={"cli_run"},
    )
    report.table(["entry", "cache", "process_s"], "CLI entry points", cases={"cli_entry"})
    report.table(["entry", "process_s"], "Imports (fastest of 3 processes)", cases={"import"})
    report.table(
        ["entry", "cache", "compile_s", "forward_compile_s", "gradient_compile_s", "run_s"],
        "Compile time of the sweep and tuning engines (fresh processes)",
        cases={"engine_compile"},
    )


if __name__ == "__main__":
    main()
