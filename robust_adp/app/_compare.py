"""`robust-adp compare`: several configs run, their metrics side by side (each with its
unit), and their signals overlaid in figures."""

import json
import math
from pathlib import Path

from ._atomic import atomic_directory, foreign_entry
from ._metric_units import bracketed, mixed_notes, with_unit
from ._provenance import provenance
from ._run import RUN_FILES, run_config, write_files
from ._run_summary import rejected_note
from .config import load_config

# (row label, key of metrics.json, format); a row appears only if some run has the key.
QUANTITIES = (
    ("status", "status", "s"),
    ("RMSE (3.44)", "rmse", ".5g"),
    ("E_T (3.45)", "energy", ".5g"),
    ("CE critic (3.46)", "critic_weight_error", ".4g"),
    ("CE actor (3.46)", "actor_weight_error", ".4g"),
    ("NDO conv. time [s]", "observer_convergence_time", ".4g"),
    ("t1 [s]", "t_final", "g"),
    ("steps", "num_steps", "d"),
    ("wall [s]", "wall_time_s", ".1f"),
)

# What a compare directory holds besides one run directory per config: the tables, the
# provenance and the overlay figures (`_figures.overlay_figures`).
COMPARE_FILES = ("table.txt", "table.json", "provenance.json", "*.png", "*.pdf", "*.svg")


def labels(configs) -> list[str]:
    """One run-directory name per config: its file's stem, with `_2`, `_3`, ... appended to
    a stem that an earlier config already has."""
    out: list[str] = []
    for config in configs:
        stem, label, k = Path(config).stem, Path(config).stem, 1
        while label in out:
            k += 1
            label = f"{stem}_{k}"
        out.append(label)
    return out


def _earlier_labels(out_dir: Path) -> list[str]:
    """The run directories an earlier compare wrote into `out_dir` (its `table.json`)."""
    try:
        table = json.loads((Path(out_dir) / "table.json").read_text())
        return [str(row["run"]) for row in table]
    except (OSError, ValueError, TypeError, KeyError):
        return []


def replace_problem(out_dir: Path, names: list[str]) -> str | None:
    """Why `compare` would refuse to replace `out_dir` (None if it would: absent, empty or
    an earlier compare directory) before writing the run directories `names` there."""
    runs = {label: RUN_FILES for label in [*names, *_earlier_labels(out_dir)]}
    entry = foreign_entry(out_dir, COMPARE_FILES, runs)
    if entry is None:
        return None
    return f"holds {entry}, which compare does not write; use another --out or remove it"


def _cell(value, spec: str, unit: str | None = None) -> str:
    if value is None:
        return "-"
    if isinstance(value, float) and not math.isfinite(value):
        return f"{value} {bracketed(unit)}".rstrip()
    return with_unit(value, spec, unit) if unit else format(value, spec)


def _units(rows: list[dict], key: str) -> tuple[str | None, bool]:
    """The unit of quantity `key` for its row label, and whether each cell needs its own
    (the runs that have it give different units)."""
    given = {row.get("units", {}).get(key) for row in rows if key in row}
    if len(given) == 1:
        return given.pop(), False
    return None, True


def format_table(rows: list[dict]) -> str:
    """The quantities down, one column per run; `-` where a run does not define one (the
    weight errors of a loop without a learner or without ideal weights). Each quantity has
    its unit in its label (`RMSE (3.44) [rad]`), or in each cell where the runs' units
    differ; a sum over channels of different units says so, with a note under the table."""
    present = [q for q in QUANTITIES if any(q[1] in row for row in rows)]
    names, per_cell = {}, {}
    for name, key, _ in present:
        unit, per_cell[key] = _units(rows, key)
        names[key] = f"{name} {bracketed(unit)}".rstrip()
    width = max(len(name) for name in names.values())
    cells = {
        key: [
            _cell(row.get(key), spec, row.get("units", {}).get(key) if per_cell[key] else None)
            for row in rows
        ]
        for _, key, spec in present
    }
    columns = [
        max(12, len(row["run"]), *(len(cells[key][i]) for _, key, _ in present))
        for i, row in enumerate(rows)
    ]
    header = f"{'':<{width}}" + "".join(
        f" {row['run']:>{c}}" for row, c in zip(rows, columns, strict=True)
    )
    lines = [header, "-" * len(header)]
    for _, key, _ in present:
        text = "".join(f" {cell:>{c}}" for cell, c in zip(cells[key], columns, strict=True))
        lines.append(f"{names[key]:<{width}}{text}")
    lines.append("")
    for row in rows:
        described = f" ({row['description']})" if row["description"] else ""
        lines.append(f"{row['run']}: {row['config']}{described}")
    notes = [f"{row['run']}: {note}" for row in rows for note in mixed_notes(row)]
    if notes:
        lines += ["", *(f"note: {note}" for note in notes)]
    return "\n".join(lines)


def _row(label: str, config, description: str, metrics: dict) -> dict:
    row = {"run": label, "config": str(config), "description": description}
    row.update({key: metrics[key] for _, key, _ in QUANTITIES if key in metrics})
    row["rmse_error_components"] = metrics.get("rmse_error_components")
    units = metrics.get("units", {})
    row["units"] = {key: units[key] for _, key, _ in QUANTITIES if key in units and key in row}
    return row


def compare(
    configs,
    out_dir: Path,
    *,
    overrides=(),
    figures: bool = True,
    figure_format: str = "png",
    progress: bool = False,
    export_cache: Path | None = None,
    echo=print,
    quiet: bool = False,
) -> list[dict]:
    """Run every config (each with `overrides`), write a run directory per config into
    `out_dir`, named by `labels` (figures in `figure_format`), with `table.txt`,
    `table.json`, `provenance.json` (`_provenance.provenance`) and, with `figures`, the
    runs' tracking errors, inputs and weights overlaid (`_figures.overlay_figures`:
    `tracking_error`, `input`, `critic_weights`, `actor_weights`), and echo the table.
    Returns one row per config: its metrics under the keys of `metrics.json`.

    Every config is loaded before the first run (a bad one is a `ConfigError` before
    anything is simulated), and `out_dir` is written whole or not at all, as
    `reproduce` writes its directory (a directory holding anything else is not replaced:
    `ValueError`)."""
    say = (lambda message: None) if quiet else echo
    names = labels(configs)
    problem = replace_problem(out_dir, names)
    if problem is not None:
        raise ValueError(f"{out_dir}: {problem}")
    studies = [load_config(config, list(overrides)) for config in configs]
    rows, datasets = [], {}
    with atomic_directory(out_dir) as tmp:
        for label, config, study in zip(names, configs, studies, strict=True):
            say(f"[compare] {label}: {config} ({study.sim.t1 - study.sim.t0:g} s simulated)")
            run = run_config(study, progress=progress, export_cache=export_cache)
            (tmp / label).mkdir()
            dataset = write_files(run, tmp / label, figures=figures, figure_format=figure_format)
            say(
                f"[compare] {label}: done in {run.metrics['wall_time_s']:.1f} s, "
                f"status {run.metrics['status']}"
            )
            rejected = rejected_note(run.metrics, run.config.loop)
            if rejected:
                say(f"[compare] {label}: note: {rejected}")
            rows.append(_row(label, config, study.description, run.metrics))
            if figures:
                datasets[label] = dataset
        if figures:
            from ._figures import overlay_figures, save

            for name, fig in overlay_figures(datasets).items():
                save(fig, tmp / f"{name}.{figure_format}")
        (tmp / "table.txt").write_text(format_table(rows) + "\n")
        (tmp / "table.json").write_text(json.dumps(rows, indent=2) + "\n")
        record = provenance(seeds={})  # the runs draw nothing at random
        (tmp / "provenance.json").write_text(json.dumps(record, indent=2) + "\n")
    echo(format_table(rows))
    return rows
