"""`robust-adp reproduce`: the thesis's studies from the shipped configs, side by side."""

import json
from pathlib import Path

from . import _thesis
from ._run import run_config, write_run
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


def format_table(rows: list[dict]) -> str:
    header = f"{'run':<18} {'quantity':<18} {'thesis':>12} {'ours':>12}  reproduces"
    lines = [header, "-" * len(header)]
    for row in rows:
        lines.append(
            f"{row['run']:<18} {row['quantity']:<18} {row['thesis']:>12.5g} {row['ours']:>12.5g}"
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
  orders of magnitude and the weights lock early (DESIGN.md section 1). We report what the
  printed description gives and do not tune unstated choices to hit Table 3.1.
- '*_printed' runs use the thesis as printed (a1_22 = 10.6, actor -1/2 R^-1, and alpha(s)
  for TV-RISE); the default runs use the resolved readings (README, Interpretation choices)."""


def reproduce(config_dir: Path, out_dir: Path, *, progress: bool = False, echo=print) -> list[dict]:
    """Run every thesis config, write each run directory and the comparison table."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for label, file, column in ARM_RUNS:
        config = load_config(Path(config_dir) / file)
        echo(f"[reproduce] {label}: {file} ({config.sim.t1:g} s simulated)")
        run = run_config(config, progress=progress)
        write_run(run, out_dir / label)
        echo(
            f"[reproduce] {label}: done in {run.metrics['wall_time_s']:.1f} s, "
            f"status {run.metrics['status']}"
        )
        rows += arm_rows(label, run.metrics, _thesis.TABLE_3_1[column])
    table = format_table(rows)
    (out_dir / "table.txt").write_text(table + "\n\n" + NOTES + "\n")
    (out_dir / "table.json").write_text(json.dumps(rows, indent=2) + "\n")
    echo(table)
    echo(NOTES)
    return rows
