"""Where the wall time of a command goes: `robust-adp run`, `sweep` and `tune` of the thesis
arm, the vessel, the three-link example and a user's pendulum from a plugin file, each in a
fresh process with an empty cache (cold) and again with the cache the first left (warm).

    python benchmarks/latency.py [--quick] [--jsonl results.jsonl]

Each command runs as a user runs it (the console script's module, `python -P -m
robust_adp.app.cli`, with Python's default bytecode caching), with `ROBUST_ADP_TIMINGS` set: the
command appends its phases (robust_adp/phases.py) as one JSON line, from which the table
takes, in seconds since the process started,

- `start-up`: the interpreter and the imports of the command (JAX, diffrax, equinox, ...);
- `loading`: reading the config or spec and checking it (the components' abstract
  evaluations included);
- `reading`: loading the traced functions from the cache (warm);
- `tracing`, with JAX's own `trace` and `lower` durations inside it;
- `compiling`: XLA's compile (`xla`), or reading JAX's compilation cache (warm);
- `simulating` (`tuning` for tune: every gradient evaluation and optimiser step);
- `writing` the outputs, and `drawing` the figures apart;
- `teardown`: the process's wall time measured from outside, less what it reported.

A tuning also gives its first gradient's time (`first_gradient_s`: from the process's start
to the end of iteration 0) and its seconds per iteration after the first. The process-start
floor `python -c "import jax, diffrax, equinox"` and `python -X importtime` of the CLI's
imports (the modules with the largest cumulative import time) close the report. With
`--quick`, the pendulum and the arm only, on short horizons.
"""

import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import CONFIGS, ROOT, Reporter, parser

EXAMPLES = ROOT / "examples"
SWEEPS = ROOT / "sweeps"

# A user's own plant, as a plugin file beside its config.
PENDULUM_PLUGIN = '''"""A pendulum: a point mass m on a massless rod of length l."""

import jax.numpy as jnp

GRAVITY = 9.81


def mass_matrix(q, p):
    return jnp.reshape(p["m"] * p["l"] ** 2, (1, 1))


def gravity(q, p):
    return p["m"] * GRAVITY * p["l"] * jnp.sin(q)


def reference(t, p):
    return p["amplitude"] * jnp.sin(p["frequency"] * t)
'''
PENDULUM_CONFIG = """description = "a pendulum from a plugin file under RISE"
plugins = ["pendulum.py"]
[plant]
kind = "euler_lagrange"
dimension = 1
M = "pendulum:mass_matrix"
G = "pendulum:gravity"
parameters = { m = [1.0], l = [0.5] }
[initial]
q = [0.0]
dq = [0.0]
[reference]
kind = "function"
function = "pendulum:reference"
parameters = { amplitude = [1.0], frequency = [2.0] }
[error_system]
kind = "sliding_variable"
a1 = [[5.0]]
[controller]
kind = "rise"
ks = [20.0]
alpha = [5.0]
beta = 1.0
sign_width = 0.05
[sim]
t1 = 10.0
rtol = 1e-7
atol = 1e-7
"""
PENDULUM_SWEEP = """name = "pendulum_gains"
base = "pendulum.toml"
chunk_size = 16
[[axis]]
path = "controller.ks"
linspace = [5.0, 50.0, 16]
"""
PENDULUM_TUNE = """name = "pendulum_gains"
base = "pendulum.toml"
gradient = "forward"
iterations = 3
[objective]
rmse = 1.0
energy = 1.0
normalise = true
[[param]]
path = "controller.ks"
log = true
lower = 1.0
upper = 200.0
"""


def _systems(user: Path, quick: bool) -> list[dict]:
    """Each system's config, sweep and tuning spec, with the overrides of each command."""
    arm_t1 = ["sim.t1=2.0"] if quick else []
    systems = [
        {
            "system": "pendulum (plugin)",
            "run": (user / "pendulum.toml", ["sim.t1=2.0"] if quick else []),
            "sweep": (user / "pendulum_sweep.toml", ["sim.t1=1.0"] if quick else []),
            "tune": (user / "pendulum_tune.toml", ["sim.t1=1.0"] if quick else ["sim.t1=5.0"]),
        },
        {
            "system": "thesis arm (RISE)",
            "run": (CONFIGS / "arm_rise.toml", arm_t1),
            "sweep": (SWEEPS / "arm_tv_rise_gains.toml", ["sim.t1=1.0"]),
            "tune": (CONFIGS / "tuning" / "arm_rise_gains.toml", ["sim.t1=1.0"]),
            "tune_iterations": 2,
        },
    ]
    if not quick:
        systems += [
            {
                "system": "vessel (NDO)",
                "run": (CONFIGS / "vessel_ndo.toml", []),
                "sweep": (SWEEPS / "vessel_ndo_scale.toml", ["sim.t1=2.0"]),
                "tune": (CONFIGS / "tuning" / "vessel_ndo_gains.toml", ["sim.t1=2.0"]),
                "tune_iterations": 2,
            },
            {
                "system": "three-link example",
                "run": (EXAMPLES / "three_link_arm.toml", ["sim.t1=2"]),
                "sweep": (EXAMPLES / "three_link_arm_sweep.toml", ["sim.t1=2"]),
                "tune": (EXAMPLES / "three_link_arm_tune.toml", []),
                "tune_iterations": 3,
            },
        ]
    return systems


def _environment(cache: Path | str, timings: Path) -> dict:
    env = dict(os.environ, ROBUST_ADP_CACHE=str(cache), ROBUST_ADP_TIMINGS=str(timings))
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    return env


def _command(args: list[str], cache, out: Path) -> dict:
    """Run `robust-adp ARGS --out OUT` in a fresh process; its phases as it reported them,
    with the wall time measured from outside."""
    timings = out.with_suffix(".timings.jsonl")
    began = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-P", "-m", "robust_adp.app.cli", *args, "--out", str(out)],
        env=_environment(cache, timings),
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    wall = time.perf_counter() - began
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} failed: {done.stderr.strip()[-800:]}")
    report = json.loads(timings.read_text().splitlines()[-1])
    return {"wall_s": wall, "report": report, "stdout": done.stdout}


def _row(measured: dict) -> dict:
    """The table's columns from one command's report."""
    report = measured["report"]
    phases = dict(report["phases"])
    phases.pop("end", None)
    row = {name: round(seconds, 3) for name, seconds in phases.items()}
    jax_totals: dict[str, float] = {}
    for record in report["records"]:
        if record["phase"] == "loading":  # the config's checks: counted in `loading`
            continue
        for key in ("trace_s", "lower_s", "xla_compile_s", "compilation_cache_read_s"):
            jax_totals[key] = jax_totals.get(key, 0.0) + record.get(key, 0.0)
    row.update({key: round(value, 3) for key, value in jax_totals.items()})
    row["process_s"] = round(measured["wall_s"], 3)
    row["teardown"] = round(measured["wall_s"] - report["wall_s"], 3)
    return row


def _tuning(measured: dict, out: Path) -> dict:
    """A tuning's first gradient (from the process's start to the end of iteration 0) and
    its seconds per iteration after the first, from its result.json."""
    result = json.loads((out / "result.json").read_text())
    tuning = next(r for r in measured["report"]["records"] if r["phase"] == "tuning")
    first = result.get("first_iteration_seconds")
    check = result.get("gradient_check") or {}
    return {
        "first_gradient_s": None if first is None else round(tuning["start_s"] + first, 3),
        "per_iteration_s": result["seconds_per_iteration"],
        "iterations": result["iterations"],
        "gradient_check": None if not check else ("agrees" if check["agrees"] else "differs"),
    }


def commands_case(report: Reporter, systems: list[dict], tmp: Path) -> None:
    """Every command of every system, cold (an empty cache of its own) then warm."""
    for system in systems:
        for command in ("run", "sweep", "tune"):
            path, overrides = system[command]
            sets = [a for o in overrides for a in ("--set", o)]
            args = [command, str(path), *sets]
            if command == "run":
                args.append("--quiet")
            if command == "tune":
                args += ["--iterations", str(system.get("tune_iterations", 3)), "--quiet"]
            if command == "sweep":
                args.append("--quiet")
            slug = re.sub(r"\W+", "_", system["system"]).strip("_") + f"_{command}"
            cache = tmp / f"cache_{slug}"
            cache.mkdir(mode=0o700)
            for label in ("cold", "warm"):
                out = tmp / f"{slug}_{label}"
                measured = _command(args, cache, out)
                where = {"system": system["system"], "command": command, "cache": label}
                row = {**where, "overrides": " ".join(overrides), **_row(measured)}
                report.emit({"case": "command", **row})
                if command == "tune":
                    report.emit({"case": "tuning", **where, **_tuning(measured, out)})


def floor_case(report: Reporter) -> None:
    """The process-start floor: the interpreter and the imports every command needs."""
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    for label, statement in (
        ("python -c pass", "pass"),
        ("import jax, diffrax, equinox", "import jax, diffrax, equinox"),
        ("import robust_adp.app.cli", "import robust_adp.app.cli"),
        ("run's imports", "import robust_adp.app.cli, robust_adp.app._run, robust_adp.app.config"),
    ):
        times = []
        for _ in range(3):
            began = time.perf_counter()
            subprocess.run([sys.executable, "-P", "-c", statement], check=True, env=env, cwd=ROOT)
            times.append(time.perf_counter() - began)
        report.emit({"case": "floor", "entry": label, "process_s": min(times), "repeats": times})


def importtime_case(report: Reporter, top: int = 15) -> None:
    """`python -X importtime` of what `robust-adp run` imports before it loads a config: the
    modules with the largest cumulative import time (each including what it imports)."""
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    statement = "import robust_adp.app.cli, robust_adp.app._run, robust_adp.app.config"
    done = subprocess.run(
        [sys.executable, "-P", "-X", "importtime", "-c", statement],
        env=env,
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    )
    rows = []
    for line in done.stderr.splitlines():
        match = re.match(r"import time:\s+(\d+) \|\s+(\d+) \|( *)(\S+)", line)
        if match:
            own, cumulative, indent, name = match.groups()
            rows.append((int(cumulative), int(own), len(indent) // 2, name))
    total = max(rows)[0] if rows else 0
    report.emit({"case": "importtime", "module": "(all)", "cumulative_s": total / 1e6})
    for cumulative, own, depth, name in sorted(rows, reverse=True)[1 : top + 1]:
        report.emit(
            {
                "case": "importtime",
                "module": name,
                "depth": depth,
                "cumulative_s": cumulative / 1e6,
                "self_s": own / 1e6,
            }
        )


def _write_user_files(user: Path) -> None:
    user.mkdir()
    (user / "pendulum.py").write_text(PENDULUM_PLUGIN)
    (user / "pendulum.toml").write_text(PENDULUM_CONFIG)
    (user / "pendulum_sweep.toml").write_text(PENDULUM_SWEEP)
    (user / "pendulum_tune.toml").write_text(PENDULUM_TUNE)


PHASES = ["start-up", "loading", "reading", "tracing", "trace_s", "lower_s", "compiling"]
PHASES += ["xla_compile_s", "compilation_cache_read_s", "simulating", "tuning", "writing"]
PHASES += ["drawing", "teardown", "process_s"]


def main():
    args = parser(__doc__.splitlines()[0]).parse_args()
    report = Reporter("latency", args)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        user = tmp / "user"
        _write_user_files(user)
        commands_case(report, _systems(user, args.quick), tmp)
    floor_case(report)
    importtime_case(report, top=8 if args.quick else 15)
    report.table(
        ["system", "command", "cache", *PHASES], "Phases of each command (s)", cases={"command"}
    )
    report.table(
        ["system", "cache", "first_gradient_s", "per_iteration_s", "iterations", "gradient_check"],
        "Tuning: to the first gradient and per iteration (s)",
        cases={"tuning"},
    )
    report.table(["entry", "process_s"], "Process-start floor (fastest of 3)", cases={"floor"})
    report.table(
        ["module", "depth", "cumulative_s", "self_s"],
        "python -X importtime of run's imports",
        cases={"importtime"},
    )


if __name__ == "__main__":
    main()
