"""Figures from a sweep's results: sensitivity curves with bands, heatmaps, histograms."""

import contextlib
import json
from pathlib import Path

import numpy as np
import xarray as xr

from .._atomic import atomic_files
from .._figures import FIGURE_FORMATS, save, subplots
from ._chunks import _bases
from ._spec import SpecError
from ._sweep import SCALAR_METRICS


def read_results(results: Path) -> xr.Dataset:
    """A sweep's results dataset (`results.nc`, or a `sweep` dataset written to netCDF),
    checked: `SpecError` (one line) for a file that is not netCDF or not a sweep's results
    (no `variant` dimension and `status`, or axes that are not among its variables)."""
    try:
        dataset = xr.load_dataset(results, engine="h5netcdf")
    except (OSError, ValueError) as error:
        reason = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise SpecError(f"{results}: not a netCDF file ({reason})") from None
    if "variant" not in dataset.dims or "status" not in dataset:
        raise SpecError(f"{results}: not a sweep's results (no variant dimension and status)")
    try:
        axes = [json.loads(dataset.attrs.get(k, "[]")) for k in ("grid_axes", "random_axes")]
    except (TypeError, json.JSONDecodeError):
        axes = None
    if axes is None or not all(isinstance(a, list) for a in axes):
        raise SpecError(f"{results}: not a sweep's results (grid_axes, random_axes unreadable)")
    missing = [name for name in axes[0] + axes[1] if name not in dataset.variables]
    if missing:
        raise SpecError(f"{results}: not a sweep's results (no values of its axis {missing[0]!r})")
    return dataset


def plot_sweep(results: Path, out_dir: Path, *, figure_format: str = "png") -> list[Path]:
    """Write one figure per metric and kind of axis, as `figure_format` (png, pdf or svg);
    returns the paths. The figures replace their earlier versions together, once all are
    drawn (`_atomic.atomic_files`)."""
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
            return _plot(dataset, out_dir, stage, figure_format)
    except BaseException:
        if created:
            with contextlib.suppress(OSError):
                out_dir.rmdir()
        raise


def _plot(dataset: xr.Dataset, out_dir: Path, stage, suffix: str) -> list[Path]:
    grid = json.loads(dataset.attrs.get("grid_axes", "[]"))
    random = json.loads(dataset.attrs.get("random_axes", "[]"))
    keys = [k for k in SCALAR_METRICS if k in dataset]
    base_of = _bases(dataset)
    bases = list(dict.fromkeys(base_of))
    ok = dataset["status"].values.astype(str) == "ok"
    written = []

    def save_staged(fig, path: Path) -> Path:
        save(fig, stage(path))
        return path

    for key in keys:
        for axis in grid:
            fig, ax = subplots(figsize=(6, 3.6))
            for base in bases:
                select = (base_of == base) & ok
                x = dataset[axis].values[select]
                y = dataset[key].values[select]
                levels = np.unique(x)
                groups = [y[x == level] for level in levels]
                median = np.array([np.median(g) for g in groups])
                low = np.array([np.quantile(g, 0.1) for g in groups])
                high = np.array([np.quantile(g, 0.9) for g in groups])
                (line,) = ax.plot(levels, median, marker=".", label=f"{base} (median)")
                if any(len(g) > 1 for g in groups):
                    ax.fill_between(
                        levels,
                        low,
                        high,
                        color=line.get_color(),
                        alpha=0.2,
                        label=f"{base} 10-90 %",
                    )
            ax.set_xlabel(axis)
            ax.set_ylabel(key)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
            failed = int((~ok).sum())
            ax.set_title(
                f"{key} against {axis}"
                + (f" ({failed} failed variants left out)" if failed else "")
            )
            written.append(save_staged(fig, out_dir / f"curve_{key}_{axis}.{suffix}"))
        if len(grid) >= 2:
            first, second = grid[:2]
            for base in bases:
                select = base_of == base
                x = dataset[first].values[select]
                y = dataset[second].values[select]
                z = np.where(ok[select], dataset[key].values[select], np.nan)
                xs, ys = np.unique(x), np.unique(y)
                image = np.full((ys.size, xs.size), np.nan)
                for i, yv in enumerate(ys):
                    for j, xv in enumerate(xs):
                        cell = z[(x == xv) & (y == yv)]
                        if cell.size and np.isfinite(cell).any():
                            image[i, j] = np.nanmedian(cell)
                fig, ax = subplots(figsize=(6, 4.5))
                mesh = ax.pcolormesh(xs, ys, image, shading="nearest")
                fig.colorbar(mesh, ax=ax, label=key)
                ax.set_xlabel(first)
                ax.set_ylabel(second)
                ax.set_title(f"{key} ({base}; blank: failed)")
                written.append(save_staged(fig, out_dir / f"heatmap_{key}_{base}.{suffix}"))
        if random:
            fig, ax = subplots(figsize=(6, 3.6))
            for base in bases:
                select = (base_of == base) & ok
                values = dataset[key].values[select]
                values = values[np.isfinite(values)]
                ax.hist(values, bins=30, alpha=0.5, label=f"{base} (n = {values.size})")
            ax.set_xlabel(key)
            ax.set_ylabel("variants")
            ax.legend(fontsize=8)
            ax.set_title(f"Monte Carlo: {key}")
            written.append(save_staged(fig, out_dir / f"histogram_{key}.{suffix}"))
    return written
