"""Figures from a sweep's results: sensitivity curves with bands, heatmaps, histograms."""

import json
from pathlib import Path

import numpy as np
import xarray as xr

from .._figures import save, subplots
from ._sweep import SCALAR_METRICS


def plot_sweep(results: Path, out_dir: Path) -> list[Path]:
    """Write one figure per metric and kind of axis; returns the paths."""
    dataset = xr.load_dataset(results, engine="h5netcdf")
    grid = json.loads(dataset.attrs.get("grid_axes", "[]"))
    random = json.loads(dataset.attrs.get("random_axes", "[]"))
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    keys = [k for k in SCALAR_METRICS if k in dataset]
    bases = list(dict.fromkeys(dataset["base"].values.astype(str)))
    ok = dataset["status"].values.astype(str) == "ok"
    written = []
    for key in keys:
        for axis in grid:
            fig, ax = subplots(figsize=(6, 3.6))
            for base in bases:
                select = (dataset["base"].values.astype(str) == base) & ok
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
            written.append(save(fig, out_dir / f"curve_{key}_{axis}.png"))
        if len(grid) >= 2:
            first, second = grid[:2]
            for base in bases:
                select = dataset["base"].values.astype(str) == base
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
                written.append(save(fig, out_dir / f"heatmap_{key}_{base}.png"))
        if random:
            fig, ax = subplots(figsize=(6, 3.6))
            for base in bases:
                select = (dataset["base"].values.astype(str) == base) & ok
                values = dataset[key].values[select]
                values = values[np.isfinite(values)]
                ax.hist(values, bins=30, alpha=0.5, label=f"{base} (n = {values.size})")
            ax.set_xlabel(key)
            ax.set_ylabel("variants")
            ax.legend(fontsize=8)
            ax.set_title(f"Monte Carlo: {key}")
            written.append(save(fig, out_dir / f"histogram_{key}.png"))
    return written
