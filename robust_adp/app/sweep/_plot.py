"""Figures from a sweep's results: each metric against each grid axis, heatmaps over the
first two grid axes and the Monte Carlo distributions, per grid point and per base.

Every axis is labelled with the `long_name` and `units` of the variable it shows; a grid axis
whose values are evenly spaced in their logarithm (`logspace`) is drawn on a log scale. The
Monte Carlo samples of one grid point are a distribution; distinct grid points are never
pooled into one (a curve has a line per point of the other grid axes, a histogram a panel
per grid point).
"""

import contextlib
import itertools
import json
import textwrap
import warnings
from pathlib import Path

import numpy as np
import xarray as xr
from matplotlib.figure import Figure

from .._atomic import atomic_files
from .._figures import FIGURE_FORMATS, axis_label, line_styles, save, subplots
from ._results import SCALAR_METRICS
from ._spec import SpecError
from ._summary import base_labels, of_base


def read_results(results: Path) -> xr.Dataset:
    """A sweep's results, loaded: a store (`results.zarr`, whose sweep must have finished) or
    a netCDF export of it. `SpecError` (one line) for a file that is neither, or not a
    sweep's results (no `status`, or axes that are not among its dimensions and variables)."""
    results = Path(results)
    if results.is_dir():
        dataset = _read_store(results)
    elif not results.is_file():  # a FIFO would be waited on forever, a device read forever
        raise SpecError(f"{results}: not a regular file, nor a sweep directory or store")
    else:
        try:
            dataset = xr.load_dataset(results, engine="h5netcdf")
        except (OSError, ValueError) as error:
            text = str(error).strip()
            reason = text.splitlines()[0] if text else type(error).__name__
            raise SpecError(f"{results}: not a netCDF file ({reason})") from None
    if "status" not in dataset:
        raise SpecError(f"{results}: not a sweep's results (no status)")
    try:
        axes = [json.loads(dataset.attrs.get(k, "[]")) for k in ("grid_axes", "random_axes")]
    except (TypeError, json.JSONDecodeError):
        axes = None
    if axes is None or not all(isinstance(a, list) for a in axes):
        raise SpecError(f"{results}: not a sweep's results (grid_axes, random_axes unreadable)")
    missing = [name for name in axes[0] if name not in dataset.dims]
    missing += [name for name in axes[1] if name not in dataset.variables]
    if missing:
        raise SpecError(f"{results}: not a sweep's results (no values of its axis {missing[0]!r})")
    return dataset


def _read_store(path: Path) -> xr.Dataset:
    from . import _store

    directory = path.parent if path.name == _store.STORE else path
    grid = _store.block_grid(directory)
    total, finished = grid.num_blocks, len(_store.done(directory, grid))
    if finished < total:
        raise SpecError(
            f"{path}: {finished} of {total} chunks done; plot once the sweep has finished"
        )
    return _store.open_results(directory)


def plot_sweep(results: Path, out_dir: Path, *, figure_format: str = "png") -> list[Path]:
    """Write the figures of `sweep_figures` to `out_dir` as `<name>.<figure_format>` (png,
    pdf or svg); returns the paths. The figures replace their earlier versions together,
    once all are drawn (`_atomic.atomic_files`)."""
    if figure_format not in FIGURE_FORMATS:
        raise ValueError(
            f"figure_format: one of {', '.join(FIGURE_FORMATS)}, got {figure_format!r}"
        )
    dataset = read_results(results)
    out_dir = Path(out_dir)
    created = not out_dir.exists()
    out_dir.mkdir(parents=True, exist_ok=True)
    try:
        with atomic_files() as stage:
            written = []
            for name, fig in sweep_figures(dataset).items():
                path = out_dir / f"{name}.{figure_format}"
                save(fig, stage(path))
                written.append(path)
            return written
    except BaseException:
        if created:
            with contextlib.suppress(OSError):
                out_dir.rmdir()
        raise


# At most this many lines in one curve figure get a legend entry, and this many panels are
# drawn in one figure of histograms or heatmaps (more grid points: the curves' bands show
# the distribution at each of them).
_MAX_LABELLED_LINES = 10
_MAX_PANELS = 12
_COLUMNS = 3
# A label is wrapped onto lines of about this many characters.
_LABEL_WIDTH = 48
# The part of the Monte Carlo samples of one grid point that a curve's band spans.
_BAND = (0.1, 0.9)


def log_spaced(values) -> bool:
    """Whether grid values are evenly spaced in their logarithm (as `logspace = [start, stop,
    num]` or `np.geomspace` gives them): at least three distinct positive values whose
    successive ratios agree (three distinct values cannot also be evenly spaced; two are
    both, and stay on a linear axis)."""
    values = np.unique(np.asarray(values, dtype=float))
    if values.size < 3 or not np.all(np.isfinite(values)) or values[0] <= 0:
        return False
    ratios = values[1:] / values[:-1]
    return bool(np.allclose(ratios, ratios[0], rtol=1e-6, atol=0))


def _wrapped(text: str) -> str:
    return "\n".join(textwrap.wrap(text, _LABEL_WIDTH)) or text


def _units(variable) -> str | None:
    """A variable's `units` for an axis label: those of several channels summed (`m, rad`)
    said to be mixed."""
    units = variable.attrs.get("units")
    if not units:
        return None
    units = str(units)
    return f"mixed: {units}" if ", " in units else units


def label_of(dataset: xr.Dataset, name: str) -> str:
    """The axis label of variable or coordinate `name`: its `long_name` and `units`."""
    variable = dataset[name]
    return _wrapped(axis_label(str(variable.attrs.get("long_name", name)), _units(variable)))


def _coordinate(dataset: xr.Dataset, dimension: str) -> str:
    """The coordinate that labels `dimension`: its own, or a zip's first member."""
    if dimension in dataset.coords:
        return dimension
    return next(name for name, c in dataset.coords.items() if c.dims == (dimension,))


def _values_along(dataset: xr.Dataset, dimension: str) -> np.ndarray:
    return np.asarray(dataset[_coordinate(dataset, dimension)].values, dtype=float)


def _point_label(dataset: xr.Dataset, dims, index) -> str:
    """`ks = 150, q_0 = 0.1 rad`: the grid point `index` of the dimensions `dims`."""
    parts = []
    for dimension, i in zip(dims, index, strict=True):
        name = _coordinate(dataset, dimension)
        unit = _units(dataset[name])
        value = f"{_values_along(dataset, dimension)[i]:.4g}"
        parts.append(f"{name} = {value}" + (f" {unit}" if unit and unit != "1" else ""))
    return ", ".join(parts)


def _ok(dataset: xr.Dataset, key: str) -> xr.DataArray:
    return dataset[key].where(dataset["status"] == "ok")


def _samples(values: xr.DataArray, index: dict) -> np.ndarray:
    """The finite values at the grid point `index` (a `sample` dimension left: its draws)."""
    point = np.asarray(values.isel(index).values, dtype=float).ravel()
    return point[np.isfinite(point)]


def _set_scale(ax, which: str, values) -> None:
    if log_spaced(values):
        (ax.set_xscale if which == "x" else ax.set_yscale)("log")


def _failed_note(dataset: xr.Dataset) -> str:
    """How many variants the figures leave out: those the plant check refused (`invalid`,
    never simulated) apart from those whose solve failed."""
    status = dataset["status"]
    invalid = int((status == "invalid").sum())
    failed = int((status != "ok").sum()) - invalid
    parts = [f"{n} {word}" for n, word in ((invalid, "invalid"), (failed, "failed")) if n]
    return f"{' and '.join(parts)} of {status.size} variants (left out)" if parts else ""


def _curve(dataset: xr.Dataset, key: str, axis: str, grid: list[str], bases) -> Figure:
    """`key` against grid axis `axis`: one line per base and point of the other grid axes
    (the median of its Monte Carlo samples, with the band of their 10-90 % quantiles; the
    value itself without samples)."""
    levels = _values_along(dataset, axis)
    order = np.argsort(levels)
    others = [d for d in grid if d != axis]
    points = list(itertools.product(*(range(dataset.sizes[d]) for d in others)))
    lines = [(base, point) for base in bases for point in points]
    labelled = len(lines) <= _MAX_LABELLED_LINES
    fig, ax = subplots(figsize=(6.4, 4.0))
    counts = set()
    for (base, point), (colour, style) in zip(lines, line_styles(len(lines)), strict=True):
        values = _ok(of_base(dataset, base), key)
        where = dict(zip(others, point, strict=True))
        groups = [_samples(values, {**where, axis: int(k)}) for k in order]
        have = [k for k, group in enumerate(groups) if group.size]
        if not have:
            continue
        counts.update(groups[k].size for k in have)
        parts = [base] if len(bases) > 1 else []
        parts += [_point_label(dataset, others, point)] if others else []
        label = "; ".join(parts) if labelled and parts else None
        x = levels[order][have]
        middle = [np.median(groups[k]) for k in have]
        ax.plot(x, middle, color=colour, ls=style, marker=".", lw=1.2, label=label)
        if any(groups[k].size > 1 for k in have):
            low, high = ([np.quantile(groups[k], q) for k in have] for q in _BAND)
            ax.fill_between(x, low, high, color=colour, alpha=0.18, lw=0)
    _set_scale(ax, "x", levels)
    ax.set_xlabel(label_of(dataset, _coordinate(dataset, axis)))
    ax.set_ylabel(label_of(dataset, key))
    ax.grid(alpha=0.3, which="both")
    notes = []
    if max(counts, default=1) > 1:
        notes.append(f"median and 10-90 % of {max(counts)} Monte Carlo samples per point")
    if not labelled:
        notes.append(f"one line per point of {', '.join(others)}")
    if ax.get_legend_handles_labels()[1]:
        ax.legend(fontsize=7, title="; ".join(notes) or None, title_fontsize=7)
    elif notes:
        ax.set_title("; ".join(notes), fontsize=8)
    note = _failed_note(dataset)
    if note:
        fig.suptitle(note, fontsize=8)
    return fig


def _edges(values: np.ndarray) -> np.ndarray:
    """The cell edges around sorted grid values: midway between neighbours (geometrically
    on a log-spaced axis), half a step beyond the ends."""
    log = log_spaced(values)
    points = np.log(values) if log else values
    if points.size == 1:
        edges = points + np.array([-0.5, 0.5]) * max(abs(points[0]), 1.0) * (0.2 if log else 1)
    else:
        middle = (points[1:] + points[:-1]) / 2
        edges = np.concatenate([[2 * points[0] - middle[0]], middle, [2 * points[-1] - middle[-1]]])
    return np.exp(edges) if log else edges


def _heatmap(dataset: xr.Dataset, key: str, grid: list[str], base: str) -> Figure | None:
    """`key` over the first two grid axes, for one base: the median of each point's Monte
    Carlo samples (the value itself without samples), one panel per point of the other grid
    axes (None where that is more than `_MAX_PANELS`); blank where every variant failed."""
    first, second = grid[:2]
    others = grid[2:]
    points = list(itertools.product(*(range(dataset.sizes[d]) for d in others)))
    if len(points) > _MAX_PANELS:
        return None
    values = _ok(of_base(dataset, base), key)
    x, y = _values_along(dataset, first), _values_along(dataset, second)
    ox, oy = np.argsort(x), np.argsort(y)
    samples = dataset.sizes.get("sample", 1)
    columns = min(len(points), _COLUMNS)
    rows = -(-len(points) // columns)
    fig, axes = subplots(rows, columns, figsize=(5.6 * columns, 4.2 * rows), squeeze=False)
    for k, point in enumerate(points):
        ax = axes.flat[k]
        part = values.isel(dict(zip(others, point, strict=True)))
        rest = [d for d in part.dims if d not in (first, second)]
        cube = part.transpose(second, first, *rest).values.reshape(y.size, x.size, -1)
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN cells stay blank
            image = np.nanmedian(cube, axis=-1)[np.ix_(oy, ox)]
        mesh = ax.pcolormesh(_edges(x[ox]), _edges(y[oy]), image, shading="flat")
        _set_scale(ax, "x", x)
        _set_scale(ax, "y", y)
        ax.set_xlabel(label_of(dataset, _coordinate(dataset, first)))
        ax.set_ylabel(label_of(dataset, _coordinate(dataset, second)))
        what = label_of(dataset, key)
        if samples > 1:
            what = _wrapped(f"median of {samples} samples: " + what.replace("\n", " "))
        fig.colorbar(mesh, ax=ax, label=what)
        if others:
            ax.set_title(_point_label(dataset, others, point), fontsize=8)
    for ax in axes.flat[len(points) :]:
        ax.set_visible(False)
    titles = [f"{base}" if len(base_labels(dataset)) > 1 else "", _failed_note(dataset)]
    titles = [t for t in titles if t]
    if titles:
        fig.suptitle("; ".join(titles) + (" (blank: left out)" if _failed_note(dataset) else ""))
    return fig


def _histograms(dataset: xr.Dataset, key: str, grid: list[str], bases) -> Figure | None:
    """The distribution of `key` over the Monte Carlo samples: one panel per grid point
    (None where that is more than `_MAX_PANELS`), one histogram per base in each."""
    points = list(itertools.product(*(range(dataset.sizes[d]) for d in grid)))
    if len(points) > _MAX_PANELS:
        return None
    everything = _ok(dataset, key).values
    everything = everything[np.isfinite(everything)]
    if not everything.size:
        bins = 30
    else:
        bins = np.histogram_bin_edges(everything, bins=30)
    columns = min(len(points), _COLUMNS)
    rows = -(-len(points) // columns)
    fig, axes = subplots(rows, columns, figsize=(5.0 * columns, 3.4 * rows), squeeze=False)
    styles = line_styles(len(bases))
    for k, point in enumerate(points):
        ax = axes.flat[k]
        where = dict(zip(grid, point, strict=True))
        for base, (colour, _) in zip(bases, styles, strict=True):
            values = _samples(_ok(of_base(dataset, base), key), where)
            label = f"{base} (n = {values.size})" if len(bases) > 1 else None
            ax.hist(values, bins=bins, color=colour, alpha=0.5, label=label)
            if len(bases) == 1:
                ax.set_ylabel(f"samples (of {values.size})")
        if len(bases) > 1:
            ax.set_ylabel("samples")
            ax.legend(fontsize=7)
        ax.set_xlabel(label_of(dataset, key))
        if grid:
            ax.set_title(_point_label(dataset, grid, point), fontsize=8)
    for ax in axes.flat[len(points) :]:
        ax.set_visible(False)
    note = _failed_note(dataset)
    if note:
        fig.suptitle(note, fontsize=8)
    return fig


def sweep_figures(dataset: xr.Dataset) -> dict[str, Figure]:
    """A sweep's figures by name, from its results (`read_results`), for each metric `key`:

    - `curve_<key>_<axis>`: against each grid axis, one line per base and point of the
      other grid axes, the median and 10-90 % band of the Monte Carlo samples per point;
    - `heatmap_<key>` (`heatmap_<key>_<base>` per labelled base): over the first two grid
      axes (the median of the samples; a panel per point of any further grid axes, up to
      12);
    - `histogram_<key>`: with Monte Carlo samples, their distribution at each grid point
      (a panel per grid point, up to 12; a histogram per base in each).

    Axes carry the long names and units of the dataset, log scales for log-spaced grids.
    """
    grid = json.loads(dataset.attrs.get("grid_axes", "[]"))
    random = json.loads(dataset.attrs.get("random_axes", "[]"))
    keys = [k for k in SCALAR_METRICS if k in dataset]
    bases = base_labels(dataset)
    figures = {}
    for key in keys:
        for axis in grid:
            figures[f"curve_{key}_{axis}"] = _curve(dataset, key, axis, grid, bases)
        if len(grid) >= 2:
            for base in bases:
                figure = _heatmap(dataset, key, grid, base)
                if figure is not None:
                    named = f"heatmap_{key}_{base}" if len(bases) > 1 else f"heatmap_{key}"
                    figures[named] = figure
        if random:
            figure = _histograms(dataset, key, grid, bases)
            if figure is not None:
                figures[f"histogram_{key}"] = figure
    return figures
