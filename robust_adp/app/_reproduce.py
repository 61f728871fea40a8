"""`robust-adp reproduce`: the thesis's studies from the shipped configs, side by side."""

import json
from pathlib import Path

import numpy as np

from .. import metrics
from . import _thesis
from ._atomic import atomic_directory, foreign_entry
from ._provenance import provenance
from ._run import RUN_FILES, run_config, write_files
from .config import load_config

# (label, config file, thesis column) for Table 3.1.
ARM_RUNS = (
    ("rise", "arm_rise.toml", "rise"),
    ("tv_rise", "arm_tv_rise.toml", "tv_rise"),
    ("rise_printed", "arm_rise_printed.toml", "rise"),
    ("tv_rise_printed", "arm_tv_rise_printed.toml", "tv_rise"),
)


def _verdict(ours: float, theirs: float, rel_tol: float) -> str:
    return "yes" if abs(ours - theirs) <= rel_tol * abs(theirs) else "NO"


def arm_rows(label: str, metrics: dict, thesis: dict) -> list[dict]:
    """Rows of the Table 3.1 comparison for one run.

    Tolerances: RMSE and E_T within 5 % count as reproduced (the thesis prints 4 digits of
    quantities that depend on unstated choices such as the sampling); CE within 20 %.
    """
    rows = [
        ("RMSE (3.44)", metrics["rmse"], thesis["rmse"], 0.05),
        ("E_T (3.45)", metrics["energy"], thesis["energy"], 0.05),
        ("CE critic (3.46)", metrics["critic_weight_error"], thesis["ce"], 0.2),
        ("CE actor (3.46)", metrics["actor_weight_error"], thesis["ce"], 0.2),
    ]
    return [
        {
            "study": "ch3_arm",
            "run": label,
            "quantity": name,
            "thesis": theirs,
            "ours": ours,
            "reproduces": _verdict(ours, theirs, tol),
        }
        for name, ours, theirs, tol in rows
    ]


VESSEL_RUNS = (("vessel_no_ndo", "vessel_no_ndo.toml"), ("vessel_ndo", "vessel_ndo.toml"))


def _row(study, run, quantity, thesis, ours, rel_tol):
    return {
        "study": study,
        "run": run,
        "quantity": quantity,
        "thesis": thesis,
        "ours": ours,
        "reproduces": _verdict(ours, thesis, rel_tol),
    }


def vessel_rows(no_ndo: dict, ndo: dict, definition: str) -> list[dict]:
    """Rows of the Chapter 4 comparison. RMSE within 5 %, the reduction within 5 %, the observer's
    convergence time within 50 % count as reproduced."""
    thesis = _thesis.CHAPTER_4
    reduction = 1 - ndo["rmse"] / no_ndo["rmse"]
    return [
        _row(
            "ch4_vessel",
            "vessel_no_ndo",
            f"RMSE {definition}",
            thesis["rmse_no_ndo"],
            no_ndo["rmse"],
            0.05,
        ),
        _row(
            "ch4_vessel", "vessel_ndo", f"RMSE {definition}", thesis["rmse_ndo"], ndo["rmse"], 0.05
        ),
        _row(
            "ch4_vessel",
            "ndo vs no_ndo",
            "RMSE reduction",
            thesis["rmse_reduction"],
            reduction,
            0.05,
        ),
        _row(
            "ch4_vessel",
            "vessel_ndo",
            "NDO conv. time [s]",
            thesis["ndo_convergence_time"],
            ndo["observer_convergence_time"],
            0.5,
        ),
    ]


def format_table(rows: list[dict]) -> str:
    width = max(len(row["quantity"]) for row in rows)
    header = f"{'run':<18} {'quantity':<{width}} {'thesis':>12} {'ours':>12}  reproduces"
    lines = [header, "-" * len(header)]
    for row in rows:
        lines.append(
            f"{row['run']:<18} {row['quantity']:<{width}} {row['thesis']:>12.5g} "
            f"{row['ours']:>12.5g}"
            f"  {row['reproduces']}"
        )
    return "\n".join(lines)


NOTES = """Notes:
- RMSE comes out about 30 % below the thesis's for both controllers (0.140 / 0.146 against
  0.207 / 0.207); an independent SciPy implementation in the tests gives the same values, so
  the gap lies in something the thesis does not state (its RMSE window or error definition),
  not in the integration. E_T reproduces within 1 % under the default readings.
- The learned weights (CE) do not reproduce under any reading tried: in the first 0.1 s the
  large initial error (|s(0)| ~ 26) collapses the critic covariance in the s-directions by ~8
  orders of magnitude and the weights lock early. We report what the
  printed description gives and do not tune unstated choices to hit Table 3.1.
- '*_printed' runs use the thesis as printed (a1_22 = 10.6, actor -1/2 R^-1, and alpha(s)
  for TV-RISE); the default runs use the resolved readings (README, Interpretation choices).
- Chapter 4: the thesis states neither the run length nor which errors its RMSE covers. We use
  one revolution of the reference circle (2 pi / 0.2 = 31.42 s) and the errors of (x, y, psi),
  sampled every 1 ms. With the NDO the error is a start-up transient, so the RMSE falls as the
  run gets longer: see rmse_vs_length.png and the RMSE-at-T rows. The NDO converges in
  milliseconds (its poles are at -780 and faster), not in the 0.5 s the thesis reports."""


# What a reproduce directory holds: a run directory per study, the table, its provenance and
# the figure.
REPRODUCE_FILES = ("table.txt", "table.json", "provenance.json", "*.png")


def replace_problem(out_dir: Path) -> str | None:
    """Why `reproduce` would refuse to replace `out_dir` (None if it would: absent, empty or
    an earlier reproduce directory)."""
    runs = {label: RUN_FILES for label, *_ in ARM_RUNS + VESSEL_RUNS}
    entry = foreign_entry(out_dir, REPRODUCE_FILES, runs)
    if entry is None:
        return None
    return f"holds {entry}, which reproduce does not write; use another --out or remove it"


def reproduce(
    config_dir: Path,
    out_dir: Path,
    *,
    progress: bool = False,
    export_cache: Path | None = None,
    echo=print,
    quiet: bool = False,
) -> list[dict]:
    """Run every thesis config, write each run directory and the comparison table (`quiet`:
    without the per-study messages; `export_cache`: as for `run_config`).

    Every config is loaded before the first run, and `out_dir` is written whole or not at
    all, as `write_run` writes a run (a directory holding anything else is not replaced:
    `ValueError`)."""
    say = (lambda message: None) if quiet else echo
    problem = replace_problem(out_dir)
    if problem is not None:
        raise ValueError(f"{out_dir}: {problem}")
    files = [(label, file) for label, file, _ in ARM_RUNS] + list(VESSEL_RUNS)
    configs = {label: load_config(Path(config_dir) / file) for label, file in files}
    with atomic_directory(out_dir) as tmp:
        rows = _reproduce(configs, dict(files), tmp, say, progress, export_cache)
    echo(format_table(rows))
    echo(NOTES)
    return rows


def _reproduce(configs, files, out_dir, say, progress, export_cache) -> list[dict]:
    rows = []
    record = provenance(seeds={})  # the studies draw nothing at random

    def run_one(label):
        config = configs[label]
        say(f"[reproduce] {label}: {files[label]} ({config.sim.t1:g} s simulated)")
        run = run_config(config, progress=progress, export_cache=export_cache)
        (out_dir / label).mkdir()
        write_files(run, out_dir / label)
        say(
            f"[reproduce] {label}: done in {run.metrics['wall_time_s']:.1f} s, "
            f"status {run.metrics['status']}"
        )
        return config, run

    for label, _, column in ARM_RUNS:
        _, run = run_one(label)
        rows += arm_rows(label, run.metrics, _thesis.TABLE_3_1[column])
    vessel = {label: run_one(label) for label, _ in VESSEL_RUNS}
    config = vessel["vessel_ndo"][0]
    components = config.metrics.error_components or [0, 1, 2]
    definition = f"({', '.join(['x', 'y', 'psi'][c] for c in components)}), 0-{config.sim.t1:g} s"
    no_ndo, ndo = (vessel[k][1].metrics for k in ("vessel_no_ndo", "vessel_ndo"))
    rows += vessel_rows(no_ndo, ndo, definition)
    curves = {}
    for label, (_, run) in vessel.items():
        error = np.asarray(run.trajectory.tracking_error)[:, components]
        curves[label] = (
            np.asarray(run.trajectory.sample_ts),
            np.asarray(metrics.rmse_against_length(error)),
        )
    for horizon in (10.0, 20.0):
        for label, (ts, curve) in curves.items():
            k = int(np.searchsorted(ts, horizon))
            thesis = _thesis.CHAPTER_4["rmse_ndo" if label == "vessel_ndo" else "rmse_no_ndo"]
            rows.append(
                _row(
                    "ch4_vessel", label, f"RMSE at T = {horizon:g} s", thesis, float(curve[k]), 0.05
                )
            )
    from ._figures import rmse_length_figure

    rmse_length_figure(
        curves,
        out_dir / "rmse_vs_length.png",
        marks={"thesis, no NDO (2.38)": 2.38, "thesis, NDO (0.81)": 0.81},
        provenance=record,
    )
    (out_dir / "table.txt").write_text(format_table(rows) + "\n\n" + NOTES + "\n")
    (out_dir / "table.json").write_text(json.dumps(rows, indent=2) + "\n")
    (out_dir / "provenance.json").write_text(json.dumps(record, indent=2) + "\n")
    return rows
