"""Figures from a sweep's results: sensitivity curves with bands, heatmaps, histograms."""

import contextlib
import json
import warnings
from pathlib import Path

import numpy as np
import xarray as xr

from .._atomic import atomic_files
from .._figures import FIGURE_FORMATS, save, subplots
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


def _along(dataset: xr.Dataset, dimension: str) -> np.ndarray:
    """The values that label `dimension`: its coordinate, or a zip's first member."""
    if dimension in dataset.coords:
        return dataset[dimension].values
    return next(c.values for c in dataset.coords.values() if c.dims == (dimension,))


def _ok_values(part: xr.Dataset, key: str) -> xr.DataArray:
    return part[key].where(part["status"] == "ok")


def _plot(dataset: xr.Dataset, out_dir: Path, stage, suffix: str) -> list[Path]:
    grid = json.loads(dataset.attrs.get("grid_axes", "[]"))
    random = json.loads(dataset.attrs.get("random_axes", "[]"))
    keys = [k for k in SCALAR_METRICS if k in dataset]
    bases = base_labels(dataset)
    failed = int((dataset["status"] != "ok").sum())
    written = []

    def save_staged(fig, path: Path) -> Path:
        save(fig, stage(path))
        return path

    for key in keys:
        for axis in grid:
            fig, ax = subplots(figsize=(6, 3.6))
            levels = _along(dataset, axis)
            for base in bases:
                values = _ok_values(of_base(dataset, base), key)
                rows = values.transpose(axis, ...).values.reshape(levels.size, -1)
                groups = [row[np.isfinite(row)] for row in rows]
                have = [k for k, g in enumerate(groups) if g.size]
                if not have:
                    continue
                x = levels[have]
                median = np.array([np.median(groups[k]) for k in have])
                (line,) = ax.plot(x, median, marker=".", label=f"{base} (median)")
                if any(groups[k].size > 1 for k in have):
                    ax.fill_between(
                        x,
                        [np.quantile(groups[k], 0.1) for k in have],
                        [np.quantile(groups[k], 0.9) for k in have],
                        color=line.get_color(),
                        alpha=0.2,
                        label=f"{base} 10-90 %",
                    )
            ax.set_xlabel(axis)
            ax.set_ylabel(key)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
            ax.set_title(
                f"{key} against {axis}"
                + (f" ({failed} failed variants left out)" if failed else "")
            )
            written.append(save_staged(fig, out_dir / f"curve_{key}_{axis}.{suffix}"))
        if len(grid) >= 2:
            first, second = grid[:2]
            for base in bases:
                values = _ok_values(of_base(dataset, base), key)
                others = [d for d in values.dims if d not in (first, second)]
                with np.errstate(all="ignore"), warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN cells stay blank
                    image = np.nanmedian(
                        values.transpose(second, first, *others).values.reshape(
                            values.sizes[second], values.sizes[first], -1
                        ),
                        axis=-1,
                    )
                fig, ax = subplots(figsize=(6, 4.5))
                mesh = ax.pcolormesh(
                    _along(dataset, first), _along(dataset, second), image, shading="nearest"
                )
                fig.colorbar(mesh, ax=ax, label=key)
                ax.set_xlabel(first)
                ax.set_ylabel(second)
                ax.set_title(f"{key} ({base}; blank: failed)")
                written.append(save_staged(fig, out_dir / f"heatmap_{key}_{base}.{suffix}"))
        if random:
            fig, ax = subplots(figsize=(6, 3.6))
            for base in bases:
                values = _ok_values(of_base(dataset, base), key).values.ravel()
                values = values[np.isfinite(values)]
                ax.hist(values, bins=30, alpha=0.5, label=f"{base} (n = {values.size})")
            ax.set_xlabel(key)
            ax.set_ylabel("variants")
            ax.legend(fontsize=8)
            ax.set_title(f"Monte Carlo: {key}")
            written.append(save_staged(fig, out_dir / f"histogram_{key}.{suffix}"))
    return written
