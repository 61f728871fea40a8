"""A run's figures, drawn from its dataset by what its variables declare (`long_name`,
`units`, channel labels, `reference_of`, `estimate_of`), and the helpers the sweep and
tuning figures share."""

import json
from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.figure import Figure
from matplotlib.ticker import ScalarFormatter

FIGURE_FORMATS = ("png", "pdf", "svg")

# Twenty colours, the strong ones of tab20 first, then their light partners; past twenty,
# the colours repeat with another line style. Dashed lines are kept for the ideal weights.
_COLOURS = tuple(colormaps["tab20"](i) for i in (*range(0, 20, 2), *range(1, 20, 2)))
_LINE_STYLES = ("-", "-.", ":")
# A zoom panel after the first tenth of the run, where a panel's lines span over three times
# more over the whole run than after that (the t = 0 transient would flatten the rest).
_TRANSIENT_FRACTION = 0.1
_TRANSIENT_RATIO = 3.0
_COLUMNS = 3  # channels per row


def subplots(nrows: int = 1, ncols: int = 1, *, figsize, squeeze: bool = True):
    """A figure and its axes without pyplot: no backend is selected and no figure is kept in
    pyplot's registry, so writing figures leaves a user's matplotlib state alone."""
    figure = Figure(figsize=figsize)
    axes = figure.subplots(nrows, ncols, squeeze=squeeze)
    plain_ticks(figure)
    return figure, axes


def plain_ticks(fig: Figure) -> None:
    """Tick labels as plain numbers on every linear axis: no offset (`1e-5 + 3.14159`) and no
    scale factor printed apart from the ticks."""
    for ax in fig.axes:
        for axis in (ax.xaxis, ax.yaxis):
            formatter = axis.get_major_formatter()
            if isinstance(formatter, ScalarFormatter):
                formatter.set_useOffset(False)
                formatter.set_scientific(False)


# Where each format keeps the provenance of a figure: a png text chunk of its own, the pdf's
# `Subject` and the svg's `Description` (the metadata keys those formats define).
_PROVENANCE_KEYS = {"png": "provenance", "pdf": "Subject", "svg": "Description"}


def save(fig: Figure, path: Path, *, provenance: dict | None = None) -> Path:
    """Write `fig` to `path`, in the format its suffix names; `provenance`
    (`_provenance.provenance`), where given, as JSON in the file's metadata (`_PROVENANCE_KEYS`:
    the png text chunk `provenance`)."""
    plain_ticks(fig)
    fig.tight_layout()
    key = _PROVENANCE_KEYS.get(Path(path).suffix.lstrip(".").lower())
    metadata = None if provenance is None or key is None else {key: json.dumps(provenance)}
    fig.savefig(path, dpi=110, metadata=metadata)
    return path


def line_styles(n: int) -> list[tuple[tuple, str]]:
    """`n` distinct `(colour, line style)` pairs, none of them dashed."""
    return [
        (_COLOURS[k % len(_COLOURS)], _LINE_STYLES[(k // len(_COLOURS)) % len(_LINE_STYLES)])
        for k in range(n)
    ]


def axis_label(label: str, unit: str | None) -> str:
    """`label [unit]`; `[-]` for a dimensionless quantity, the label alone without a unit."""
    if not unit:
        return label
    return f"{label} [{'-' if unit == '1' else unit}]"


# The units of a signal whose component declares none (`_run.UNKNOWN_UNITS`): no unit shown.
_UNKNOWN_UNITS = "unknown"


def _unit(unit) -> str | None:
    unit = None if unit is None else str(unit)
    return None if not unit or unit == _UNKNOWN_UNITS else unit


def _channels(dataset, name: str) -> tuple[list[str], list[str | None]]:
    """The channel labels and units of a variable on time (a scalar one is one channel): its
    `channel_labels` (a netCDF file gives a single one back as a string), else the labels of
    its channel dimension, and its `<name>_units` coordinate, else its `units`."""
    variable = dataset[name]
    long_name = variable.attrs.get("long_name", name)
    if variable.ndim < 2:
        return [long_name], [_unit(variable.attrs.get("units"))]
    dim = variable.dims[1]
    size = variable.shape[1]
    declared = variable.attrs.get("channel_labels")
    declared = [declared] if isinstance(declared, str) else declared
    if declared is not None and len(declared) == size:
        labels = [str(label) for label in declared]
    elif dim in dataset.coords:
        labels = [str(label) for label in dataset[dim].values]
    else:
        labels = [f"{name.rsplit('.', 1)[-1]}{k + 1}" for k in range(size)]
    if f"{name}_units" in dataset.coords:
        units = [_unit(unit) for unit in dataset[f"{name}_units"].values]
    else:
        units = [_unit(variable.attrs.get("units"))] * size
    return labels, units


def _long_name(dataset, name: str) -> str:
    return dataset[name].attrs.get("long_name", name)


def _span(values: np.ndarray) -> float:
    finite = values[np.isfinite(values)]
    return float(np.ptp(finite)) if finite.size else 0.0


def _transient_end(t: np.ndarray, panels) -> float | None:
    """Where the zoom panels start, or None where no panel needs one (`panels`: the lines of
    each panel, `(time, lines)`)."""
    cut = t[0] + _TRANSIENT_FRACTION * (t[-1] - t[0])
    late = t >= cut
    if late.sum() < 2 or late.all():
        return None
    for lines in panels:
        whole, after = _span(lines), _span(lines[late])
        if whole > 0 and whole > _TRANSIENT_RATIO * after:
            return float(cut)
    return None


def _panels(n: int, zoom: bool, *, width: float = 4.6, height: float = 2.9):
    """A figure with one panel per channel, `_COLUMNS` to a row, each followed by its zoom
    panel below it when `zoom`; returns the figure and, per channel, its axes (whole run,
    then zoom)."""
    columns = min(n, _COLUMNS)
    rows = -(-n // columns)
    per = 2 if zoom else 1
    fig, axes = subplots(
        rows * per, columns, figsize=(width * columns, height * rows * per), squeeze=False
    )
    panels = []
    for k in range(n):
        row, column = divmod(k, columns)
        panels.append([axes[row * per + i, column] for i in range(per)])
    for k in range(n, rows * columns):
        row, column = divmod(k, columns)
        for i in range(per):
            axes[row * per + i, column].set_visible(False)
    return fig, panels


def _time_figure(dataset, series, title: str) -> Figure:
    """One panel per channel of the first series' variable, each series a line (`series`:
    `(variable, legend label, line properties)`), and a zoom panel after the transient."""
    t = dataset["time"].values
    labels, units = _channels(dataset, series[0][0])
    values = [dataset[name].values.reshape(t.shape[0], -1) for name, _, _ in series]
    cut = _transient_end(t, [np.stack([v[:, k] for v in values], 1) for k in range(len(labels))])
    fig, panels = _panels(len(labels), cut is not None)
    for k, axes in enumerate(panels):
        for i, ax in enumerate(axes):
            keep = t >= cut if i else slice(None)
            for (_, label, style), value in zip(series, values, strict=True):
                ax.plot(t[keep], value[keep, k], lw=1, label=label, **style)
            ax.set_xlabel("t [s]")
            ax.set_ylabel(axis_label(labels[k], units[k]))
            ax.grid(alpha=0.3)
            if i:
                ax.set_title(f"after t = {cut:g} s", fontsize=8, loc="left")
    if len(series) > 1:
        panels[0][0].legend(fontsize=8, loc="best")
    fig.suptitle(title)
    return fig


def _weights_figure(dataset, name: str, ideal) -> Figure:
    """Every weight against time, each in its own (colour, line style), the ideal weights as
    dashed lines of the same colour; a zoom panel after the transient."""
    t = dataset["time"].values
    weights = dataset[name].values
    labels, units = _channels(dataset, name)
    cut = _transient_end(t, [weights])
    rows = 1 if cut is None else 2
    fig, axes = subplots(rows, 1, figsize=(8.5, 3.4 * rows), squeeze=False)
    for i, ax in enumerate(axes[:, 0]):
        keep = t >= cut if i else slice(None)
        for k, (colour, style) in enumerate(line_styles(weights.shape[1])):
            ax.plot(t[keep], weights[keep, k], color=colour, ls=style, lw=1, label=labels[k])
            if ideal is not None:
                ax.axhline(ideal[k], color=colour, ls="--", lw=0.9, label=f"{labels[k]} ideal")
        ax.set_xlabel("t [s]")
        ax.set_ylabel(axis_label(_long_name(dataset, name), units[0]))
        ax.grid(alpha=0.3)
        if i:
            ax.set_title(f"after t = {cut:g} s", fontsize=8, loc="left")
    entries = weights.shape[1] * (1 if ideal is None else 2)
    axes[0, 0].legend(
        fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), ncol=1 if entries <= 12 else 2
    )
    title = _long_name(dataset, name)
    fig.suptitle(title[:1].upper() + title[1:] + ("  (dashed: ideal)" if ideal is not None else ""))
    return fig


def _path_figure(dataset, tracked: str, reference: str) -> Figure | None:
    """The planar path, for a tracked coordinate with channels `x` and `y` in one unit."""
    labels, units = _channels(dataset, tracked)
    if not {"x", "y"} <= set(labels):
        return None
    i, j = labels.index("x"), labels.index("y")
    if units[i] != units[j]:
        return None
    actual, target = dataset[tracked].values, dataset[reference].values
    fig, ax = subplots(figsize=(5, 5))
    ax.plot(target[:, i], target[:, j], "k--", lw=1, label="reference")
    ax.plot(actual[:, i], actual[:, j], "C0", lw=1, label="actual")
    ax.plot(actual[0, i], actual[0, j], "C0o", ms=4, label="start")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(axis_label("x", units[i]))
    ax.set_ylabel(axis_label("y", units[j]))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"Planar path: {_long_name(dataset, tracked)}")
    return fig


def rmse_length(curves: dict, marks: dict | None = None, units: str | None = None) -> Figure:
    """RMSE (3.44) of the first T seconds against T, one curve per run (`units`: those of
    the tracking error)."""
    fig, ax = subplots(figsize=(6.5, 3.6))
    for label, (t, values) in curves.items():
        ax.plot(t[1:], values[1:], lw=1.2, label=label)
    for label, value in (marks or {}).items():
        ax.axhline(value, ls=":", color="k", lw=0.8)
        ax.annotate(label, (ax.get_xlim()[1], value), ha="right", va="bottom", fontsize=8)
    ax.set_xlabel("run length T [s]")
    ax.set_ylabel(axis_label("RMSE over [0, T]", units))
    ax.set_yscale("log")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title("RMSE depends on the run length")
    return fig


def rmse_length_figure(
    curves: dict, path: Path, marks: dict | None = None, *, provenance: dict | None = None
) -> Path:
    """`rmse_length` written to `path` (with `provenance` in its metadata, as `save`)."""
    return save(rmse_length(curves, marks), path, provenance=provenance)


def _rmse_curve(dataset, metrics: dict) -> Figure:
    samples = dataset["sample.tracking_error"].values
    _, units = _channels(dataset, "sample.tracking_error")
    components = metrics.get("rmse_error_components")
    if components is not None:
        samples, units = samples[:, components], [units[k] for k in components]
    curve = np.sqrt(np.cumsum(np.sum(samples**2, axis=1)) / np.arange(1, samples.shape[0] + 1))
    unit = units[0] if len(set(units)) == 1 else "mixed: " + ", ".join(u or "?" for u in units)
    return rmse_length({"this run": (dataset["sample_time"].values, curve)}, units=unit)


# The figure of the estimates of each signal (named after what the thesis's figures show).
_LUMPED = "signals.lumped_uncertainty"
_ESTIMATE_FIGURES = {_LUMPED: "estimate", "signals.disturbance": "disturbance"}


def _same(dataset, first: str, second: str) -> bool:
    return (
        first in dataset
        and second in dataset
        and np.array_equal(dataset[first].values, dataset[second].values)
    )


def run_figures(dataset, metrics: dict) -> dict[str, Figure]:
    """A run's figures by name, from its dataset (`trajectory_dataset`) and metrics:

    - `tracking`: each channel of the coordinate the reference is for (`reference_of`)
      against the reference, and `path` where its channels `x` and `y` make a plane;
    - `errors`: the tracking error; `input`: the plant input;
    - `estimate`: the estimates of the lumped uncertainty (`estimate_of`; none without a
      robust term that estimates it), against it;
    - `disturbance`: the disturbance and its estimates (where it is not zero, and not the
      lumped uncertainty already drawn with its estimates);
    - one figure per vector of the learning state (`critic_weights`, `actor_weights`), with
      the ideal weights of `metrics` dashed;
    - `rmse_vs_length`: the RMSE of the first T seconds against T.

    Every panel has its units in the axis labels and a zoom panel after the transient where
    that would flatten the rest.
    """
    figures = {}
    references = [name for name in dataset.data_vars if "reference_of" in dataset[name].attrs]
    for reference in references:
        tracked = dataset[reference].attrs["reference_of"]
        if tracked not in dataset:
            continue
        figures["tracking"] = _time_figure(
            dataset,
            [
                (tracked, "actual", {"color": "C0"}),
                (reference, "reference", {"color": "k", "ls": "--"}),
            ],
            f"Tracking: {_long_name(dataset, tracked)}",
        )
        path = _path_figure(dataset, tracked, reference)
        if path is not None:
            figures["path"] = path
    error = "signals.tracking_error"
    figures["errors"] = _time_figure(
        dataset,
        [(error, _long_name(dataset, error), {"color": "C3"})],
        f"{_long_name(dataset, error)} (RMSE {metrics['rmse']:.4g})",
    )
    figures["input"] = _time_figure(
        dataset,
        [("signals.plant_input", _long_name(dataset, "signals.plant_input"), {"color": "C0"})],
        _long_name(dataset, "signals.plant_input").capitalize(),
    )
    for target, figure in _ESTIMATE_FIGURES.items():
        estimates = [
            name for name in dataset.data_vars if dataset[name].attrs.get("estimate_of") == target
        ]
        if target not in dataset or not (estimates or figure == "disturbance"):
            continue
        if not estimates and not np.any(dataset[target].values):
            continue
        if not estimates and "estimate" in figures and _same(dataset, target, _LUMPED):
            continue  # the lumped uncertainty is the disturbance, already drawn
        series = [(target, f"true {_long_name(dataset, target)}", {"color": "k"})]
        series += [
            (name, _long_name(dataset, name), {"color": f"C{k + 1}", "ls": "--"})
            for k, name in enumerate(estimates)
        ]
        title = _long_name(dataset, target)
        figures[figure] = _time_figure(
            dataset,
            series,
            title[:1].upper() + title[1:] + (" and its estimate" if estimates else ""),
        )
    ideal = np.asarray(metrics["ideal_weights"]) if "ideal_weights" in metrics else None
    for name in dataset.data_vars:
        if name.startswith("state.learner.") and dataset[name].ndim == 2:
            matches = ideal is not None and ideal.shape == (dataset[name].shape[1],)
            weighted = name in ("state.learner.critic_weights", "state.learner.actor_weights")
            figure = name.removeprefix("state.learner.").replace(".", "_")
            figures[figure] = _weights_figure(
                dataset, name, ideal if matches and weighted else None
            )
    figures["rmse_vs_length"] = _rmse_curve(dataset, metrics)
    return figures


def plot_run(dataset, metrics: dict, out_dir: Path, figure_format: str = "png") -> list[Path]:
    """Write the run's figures (`run_figures`) to `out_dir` as `<name>.<figure_format>`
    (png, pdf or svg); returns their paths."""
    if figure_format not in FIGURE_FORMATS:
        raise ValueError(
            f"figure_format: one of {', '.join(FIGURE_FORMATS)}, got {figure_format!r}"
        )
    out_dir = Path(out_dir)
    return [
        save(fig, out_dir / f"{name}.{figure_format}")
        for name, fig in run_figures(dataset, metrics).items()
    ]


# The figures of `compare`: the compared runs' signal of each, overlaid.
OVERLAYS = {
    "tracking_error": "signals.tracking_error",
    "input": "signals.plant_input",
    "critic_weights": "state.learner.critic_weights",
    "actor_weights": "state.learner.actor_weights",
}


def _overlay(datasets: dict, name: str) -> Figure | None:
    """Variable `name` of every run that has it with the channels (labels and units) of the
    first that has it: one panel per channel, one line per run, a zoom panel after the
    transient where any run needs one; the ideal weights dashed where a run has them."""
    having = {label: d for label, d in datasets.items() if name in d and d[name].ndim == 2}
    if not having:
        return None
    channels = _channels(next(iter(having.values())), name)
    runs = {label: d for label, d in having.items() if _channels(d, name) == channels}
    left_out = [label for label in having if label not in runs]
    labels, units = channels
    cuts = []
    for dataset in runs.values():
        values = dataset[name].values
        cut = _transient_end(dataset["time"].values, [values[:, [k]] for k in range(len(labels))])
        cuts.append(cut)
    zoom = any(cut is not None for cut in cuts)
    cut = max((c for c in cuts if c is not None), default=None)
    fig, panels = _panels(len(labels), zoom)
    styles = line_styles(len(runs))
    ideal = next((d["ideal_weights"].values for d in runs.values() if "ideal_weights" in d), None)
    weights = name.startswith("state.learner.") and name.endswith("_weights")
    for k, axes in enumerate(panels):
        for i, ax in enumerate(axes):
            for (label, dataset), (colour, style) in zip(runs.items(), styles, strict=True):
                t = dataset["time"].values
                keep = t >= cut if i else slice(None)
                values = dataset[name].values[keep, k]
                ax.plot(t[keep], values, color=colour, ls=style, lw=1, label=label)
            if weights and ideal is not None and ideal.shape == (len(labels),):
                ax.axhline(ideal[k], color="k", ls="--", lw=0.9, label="ideal")
            ax.set_xlabel("t [s]")
            ax.set_ylabel(axis_label(labels[k], units[k]))
            ax.grid(alpha=0.3)
            if i:
                ax.set_title(f"after t = {cut:g} s", fontsize=8, loc="left")
    panels[0][0].legend(fontsize=8, loc="best")
    title = _long_name(next(iter(runs.values())), name)
    title = title[:1].upper() + title[1:] + " of the compared runs"
    if left_out:
        title += f" ({', '.join(left_out)}: other channels, not drawn)"
    fig.suptitle(title)
    return fig


def overlay_figures(datasets: dict) -> dict[str, Figure]:
    """The figures of `compare` by name (`OVERLAYS`): the tracking error, the plant input and,
    where runs have them, the critic and actor weights of every run (`datasets`: each run's
    `trajectory_dataset` by its label) overlaid, one panel per channel."""
    figures = {}
    for figure, name in OVERLAYS.items():
        drawn = _overlay(datasets, name)
        if drawn is not None:
            figures[figure] = drawn
    return figures
