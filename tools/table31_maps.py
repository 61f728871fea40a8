"""The Table 3.1 maps beside the thesis's numbers: tables and the figures of
docs/reproduction.md, from finished `sweeps/table31_*.toml` sweeps and runs.

    python tools/table31_maps.py runs/maps                          # tables
    python tools/table31_maps.py runs/maps --figures docs/figures   # and the figures

`runs/maps/<name>` is the sweep directory of `sweeps/table31_<name>.toml` (maps not run yet are
skipped); `runs/maps/run_<label>` are run directories (`robust-adp run ... --out`) whose
1 ms samples give the RMSE definitions. docs/reproduction.md lists the commands.
"""

import argparse
import json
from pathlib import Path

import numpy as np
import xarray as xr
from matplotlib.ticker import NullFormatter

from robust_adp import metrics
from robust_adp.app._figures import save, subplots
from robust_adp.app._thesis import TABLE_3_1
from robust_adp.app.sweep._plot import read_results

# The three quantities of each column of Table 3.1 (the actor's CE is reported beside them).
QUANTITIES = (("rmse", "RMSE"), ("energy", "E_T"), ("critic_weight_error", "CE critic"))
THESIS_KEY = {"rmse": "rmse", "energy": "energy", "critic_weight_error": "ce"}
THESIS_KEY["actor_weight_error"] = "ce"
BASES = ("rise", "tv_rise")
COLOURS = {"rise": "#1f77b4", "tv_rise": "#d62728"}
LABELS = {"rise": "RISE", "tv_rise": "TV-RISE"}


def thesis(base: str, key: str) -> float:
    return TABLE_3_1[base][THESIS_KEY[key]]


def relative_errors(ds: xr.Dataset) -> dict[str, xr.DataArray]:
    """`(ours - thesis) / thesis` of each quantity, per base."""
    out = {}
    for key in (*THESIS_KEY,):
        target = xr.DataArray([thesis(b, key) for b in ds["base"].values], dims="base")
        out[key] = (ds[key] - target) / target
    return out


def distance(ds: xr.DataArray | xr.Dataset) -> xr.DataArray:
    """The RMS of the relative errors of RMSE, E_T and CE critic (one column of the table):
    `sqrt(L / 3)` for the tuning objective `L` with those three targets."""
    errors = relative_errors(ds)
    return np.sqrt(sum(errors[k] ** 2 for k, _ in QUANTITIES) / len(QUANTITIES))


def load_maps(root: Path, prefix: str = "table31_") -> dict[str, xr.Dataset]:
    """The finished sweeps under `root` whose spec's name starts with `prefix`, by directory."""
    maps = {}
    for directory in sorted(Path(root).iterdir()):
        if (directory / "results.zarr").exists():
            try:
                ds = read_results(directory)
            except ValueError as error:  # not finished yet
                print(f"skipped {directory.name}: {error}")
                continue
            if ds.attrs.get("title", "").startswith(prefix):
                maps[directory.name] = ds
    return maps


def weights_gap(ds: xr.Dataset) -> xr.DataArray:
    """`|Wc(T) - W_table|`: the learned critic weights against the weights Table 3.1 prints
    for the same controller (not the ideal W of (3.39), which CE measures against)."""
    printed = xr.DataArray(
        [TABLE_3_1[str(b)]["weights"] for b in ds["base"].values], dims=("base", "weight")
    )
    return np.sqrt(((ds["final_critic_weights"] - printed) ** 2).sum("weight"))


def _coordinates(ds: xr.Dataset) -> list[str]:
    dims = [d for d in ds["status"].dims if d != "base"]
    names = []
    for dim in dims:
        names.append(
            dim if dim in ds.coords else next(c for c in ds.coords if ds[c].dims == (dim,))
        )
    return names


def table(name: str, ds: xr.Dataset) -> str:
    """Every variant of one map with its metrics, their relative errors and its distance."""
    lines = [f"## {name}: {ds.attrs.get('description', '')}"]
    dims = [d for d in ds["status"].dims if d != "base"]
    coords = {d: [c for c in ds.coords if ds[c].dims == (d,)] for d in dims}
    head = "  ".join(f"{c:>12}" for d in dims for c in coords[d][:1])
    lines.append(
        f"{'base':8} {head}  {'RMSE':>8} {'E_T':>10} {'CE crit':>8} {'CE act':>8} {'dist':>6}"
        f" {'|W-Wtab|':>8} status"
    )
    gap = weights_gap(ds)
    for base in ds["base"].values:
        one = ds.sel(base=base)
        d = distance(ds).sel(base=base)
        g = gap.sel(base=base)
        for index in np.ndindex(*[one.sizes[k] for k in dims]):
            at = dict(zip(dims, index, strict=True))
            row = one.isel(at)
            values = "  ".join(f"{float(row[coords[k][0]]):12.5g}" for k in dims)
            lines.append(
                f"{str(base):8} {values}  {float(row['rmse']):8.4f} {float(row['energy']):10.5g} "
                f"{float(row['critic_weight_error']):8.4f} {float(row['actor_weight_error']):8.4f} "
                f"{float(d.isel(at)):6.3f} {float(g.isel(at)):8.4f} {row['status'].values}"
            )
        best = d.where(one["status"] == "ok")
        if bool(best.notnull().any()):
            at = {k: int(v) for k, v in best.argmin(dim=dims).items()}
            where = ", ".join(
                f"{coords[k][0]}={float(one[coords[k][0]].isel({k: at[k]})):.4g}" for k in dims
            )
            lines.append(f"  best {base}: distance {float(best.isel(at)):.3f} at {where}")
        ce = one["critic_weight_error"].where(one["status"] == "ok")
        if bool(ce.notnull().any()):
            printed = thesis(str(base), "critic_weight_error")
            lines.append(f"  lowest CE critic {base}: {float(ce.min()):.4f} (thesis {printed})")
    return "\n".join(lines)


def joint_distance(ds: xr.Dataset) -> xr.DataArray:
    """The RMS of the six relative errors (RMSE, E_T and CE critic of both columns) of each
    variant: a map that gives both controllers the same values, as every table31 map does."""
    errors = relative_errors(ds)
    total = sum((errors[k] ** 2).sum("base") for k, _ in QUANTITIES)
    ok = (ds["status"] == "ok").all("base")
    return np.sqrt(total / (2 * len(QUANTITIES))).where(ok)


def sensitivity(maps: dict[str, xr.Dataset]) -> str:
    """Per map and controller, the range of each quantity over the map's variants (relative to
    the thesis for RMSE and E_T), and the variant closest to all six numbers."""
    lines = ["## Sensitivity: each quantity's range over each map (ok variants)"]
    lines.append(
        f"{'map':22} {'base':8} {'RMSE range':>18} {'vs thesis':>16} {'E_T vs thesis':>16}"
        f" {'CE critic range':>18}"
    )
    for name, ds in maps.items():
        errors = relative_errors(ds)
        for base in BASES:
            if base not in ds["base"].values:
                continue
            ok = ds["status"].sel(base=base) == "ok"
            rmse = ds["rmse"].sel(base=base).where(ok)
            de = 100 * errors["energy"].sel(base=base).where(ok)
            dr = 100 * errors["rmse"].sel(base=base).where(ok)
            ce = ds["critic_weight_error"].sel(base=base).where(ok)
            lines.append(
                f"{name:22} {base:8} {float(rmse.min()):8.4f}-{float(rmse.max()):.4f}"
                f" {float(dr.min()):+7.1f}..{float(dr.max()):+5.1f}%"
                f" {float(de.min()):+7.1f}..{float(de.max()):+5.1f}%"
                f" {float(ce.min()):9.4f}-{float(ce.max()):.4f}"
            )
    lines.append("")
    lines.append("## Closest variant of each map to all six numbers (RMS of the relative errors)")
    for name, ds in maps.items():
        if set(ds["base"].values) != set(BASES):
            continue
        joint = joint_distance(ds)
        if not bool(joint.notnull().any()):
            continue
        dims = list(joint.dims)
        at = {k: int(v) for k, v in joint.argmin(dim=dims).items()}
        row = ds.isel(at)
        shown = [
            c
            for d in dims
            for c in [c for c in ds.coords if ds[c].dims == (d,)][: None if d == "sample" else 1]
        ]
        where = ", ".join(f"{c}={float(row[c]):.4g}" for c in shown)
        numbers = "  ".join(
            f"{LABELS[b]}: RMSE {float(row['rmse'].sel(base=b)):.4f} "
            f"E_T {float(row['energy'].sel(base=b)):.4e} "
            f"CE {float(row['critic_weight_error'].sel(base=b)):.4f}"
            for b in BASES
        )
        lines.append(f"{name:22} {float(joint.isel(at)):.3f}  {numbers}  at {where}")
    return "\n".join(lines)


def _thesis_lines(ax, key, scale=1.0):
    for base in BASES:
        ax.axhline(scale * thesis(base, key), color=COLOURS[base], ls="--", lw=0.8)


def _curve(ax, x, ds, key, dim, fixed=None, scale=1.0):
    for base in BASES:
        one = ds.sel(base=base)
        if fixed:
            one = one.isel(fixed)
        y = one[key].where(one["status"] == "ok")
        ax.plot(x, scale * y.values, "o-", ms=2, lw=1, color=COLOURS[base], label=LABELS[base])


# The one-at-a-time maps: (map, dimension, coordinate shown, its label, log x, other dims fixed).
ONE_AT_A_TIME = (
    ("normaliser", "v", "v", "normaliser v (printed 1)", True, None),
    ("kc", "kc", "kc", "critic gain kc (printed 800)", True, None),
    ("covariance0", "covariance_scale", "covariance0_0", "lam(0)_11 (printed 100)", True, None),
    ("probing", "amplitude", "amplitude", "probing amplitude (printed 75)", False, {"t_off": 2}),
    ("probing", "t_off", "t_off", "probing off at [s] (25)", False, {"amplitude": 3}),
    ("frequency", "frequency_scale", "frequency_0_0_1", "probing frequencies x k", True, None),
    ("model", "model_scale", "zeta_0", "model zeta_1 (plant 5)", False, None),
    ("a1", "a1_22", "a1_22", "a1_22 (printed 10.6)", False, {"actor_factor": 1}),
    ("actor_gains", "ka1", "ka1", "ka1 (printed 0.02)", True, {"ka2": 1}),
    ("actor_gains", "ka2", "ka2", "ka2 (printed 2)", True, {"ka1": 2}),
)


def one_at_a_time_figure(maps, path, record):
    panels = [p for p in ONE_AT_A_TIME if p[0] in maps]
    if not panels:
        return None
    fig, axes = subplots(3, len(panels), figsize=(1.55 * len(panels), 5.0), squeeze=False)
    titles = {"rmse": "RMSE [rad]", "energy": "E_T [1e6]", "critic_weight_error": "CE critic"}
    for j, (name, dim, coord, label, log, fixed) in enumerate(panels):
        ds = maps[name]
        x = ds[coord].values
        if name == "frequency":
            x = x / 28.0
        for i, (key, _) in enumerate(QUANTITIES):
            ax = axes[i, j]
            scale = 1e-6 if key == "energy" else 1.0
            _curve(ax, x, ds, key, dim, fixed, scale)
            _thesis_lines(ax, key, scale)
            title = titles[key]
            if log:
                ax.set_xscale("log")
                ax.xaxis.set_minor_formatter(NullFormatter())
            if key == "critic_weight_error":
                ax.set_yscale("log")
            ax.grid(alpha=0.3)
            if j == 0:
                ax.set_ylabel(title, fontsize=8)
            if i == 2:
                ax.set_xlabel(label, fontsize=6)
            ax.tick_params(labelsize=5)
    axes[0, 0].legend(fontsize=5)
    fig.suptitle("One choice at a time, no covariance resetting (dashed: the thesis)", fontsize=8)
    return save(fig, path, provenance=record)


def reset_figure(ds, path, record):
    fig, axes = subplots(1, 2, figsize=(9, 3.6), squeeze=False)
    for ax, base in zip(axes[0], BASES, strict=True):
        one = ds.sel(base=base)
        ce = one["critic_weight_error"].where(one["status"] == "ok").transpose("phi0", "phi1")
        image = ax.imshow(np.log10(ce.values), origin="lower", aspect="auto", cmap="viridis")
        ax.set_xticks(range(one.sizes["phi1"]), [f"{v:g}" for v in one["phi1"].values])
        ax.set_yticks(range(one.sizes["phi0"]), [f"{v:.3g}" for v in one["phi0"].values])
        ax.set_xlabel("phi1 (reset when lambda_min(lam) falls to it)")
        ax.set_ylabel("phi0 (reset to phi0 I)")
        for (i, k), value in np.ndenumerate(ce.values):
            text = "-" if not np.isfinite(value) else f"{value:.2g}"
            light = np.isfinite(value) and np.log10(value) > -1.5
            ax.text(k, i, text, ha="center", va="center", fontsize=7, color="k" if light else "w")
        level = np.log10(thesis(base, "critic_weight_error"))
        ax.contour(
            np.log10(ce.values), levels=[level], colors="r", linewidths=1.2, linestyles="solid"
        )
        printed = thesis(base, "critic_weight_error")
        ax.set_title(f"{LABELS[base]}: CE critic (red line: the thesis's {printed})", fontsize=9)
        fig.colorbar(image, ax=ax, label="log10 CE")
    return save(fig, path, provenance=record)


def covariance_figure(ds, path, record):
    """CE against the scale of lam(0), without resetting (the printed lam(0) at 1)."""
    fig, ax = subplots(figsize=(4.6, 3.2))
    scale = ds["covariance0_0"].values / 100.0
    _curve(ax, scale, ds, "critic_weight_error", "covariance_scale")
    _thesis_lines(ax, "critic_weight_error")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("k: lam(0) = k diag(100, 300, 300, 1, ...)")
    ax.set_ylabel("CE critic")
    ax.set_title("No resetting (dashed: the thesis)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return save(fig, path, provenance=record)


def monte_carlo_figure(ds, path, record, x="phi1", colour="phi0"):
    """Each draw's CE against one of its parameters (coloured by another), and its RMSE and
    E_T errors, both controllers; the thesis's values dashed."""
    fig, axes = subplots(1, 2, figsize=(9, 3.6), squeeze=False)
    left, right = axes[0]
    markers = {"rise": "o", "tv_rise": "^"}
    for base in BASES:
        one = ds.sel(base=base)
        ok = (one["status"] == "ok").values
        values = one[x].values[ok]
        shade = np.log10(one[colour].values[ok])
        ce = one["critic_weight_error"].values[ok]
        image = left.scatter(
            values, ce, c=shade, marker=markers[base], s=18, cmap="viridis", label=LABELS[base]
        )
        errors = {k: v.sel(base=base) for k, v in relative_errors(ds).items()}
        right.scatter(
            100 * errors["rmse"].values[ok],
            100 * errors["energy"].values[ok],
            c=np.log10(ce),
            marker=markers[base],
            s=18,
            cmap="magma",
            label=LABELS[base],
        )
    _thesis_lines(left, "critic_weight_error")
    left.set_xscale("log")
    left.set_yscale("log")
    left.set_xlabel(x)
    left.set_ylabel("CE critic")
    fig.colorbar(image, ax=left, label=f"log10 {colour}")
    left.legend(fontsize=7)
    right.axhline(0, color="0.5", lw=0.6)
    right.axvline(0, color="0.5", lw=0.6)
    right.set_xlabel("RMSE - thesis [%]")
    right.set_ylabel("E_T - thesis [%]")
    right.set_title("colour: log10 CE critic", fontsize=9)
    for ax in (left, right):
        ax.grid(alpha=0.3)
    return save(fig, path, provenance=record)


# The RMSE definitions compared: (label, reduction, window as fractions of the run or times).
DEFINITIONS = (
    ("norm (3.44)", "norm", None),
    ("mean", "mean", None),
    ("sum", "sum", None),
    ("norm, 0-25 s", "norm", (0.0, 25.0)),
    ("norm, 1-35 s", "norm", (1.0, 35.0)),
)


def run_samples(run_dir: Path):
    with xr.open_dataset(run_dir / "trajectory.nc", engine="h5netcdf") as data:
        return data["sample_time"].values, data["sample.tracking_error"].values


def rmse_of(ts, error, reduction, window):
    mask = None if window is None else metrics.window_mask(ts, window)
    return float(metrics.rmse(error, reduction=reduction, mask=mask))


def rmse_table(runs: dict[str, Path]) -> str:
    """Every definition of `DEFINITIONS` on each run's 1 ms samples."""
    lines = ["## RMSE definitions (1 ms samples of the runs)"]
    lines.append(f"{'run':16}" + "".join(f"{label:>15}" for label, *_ in DEFINITIONS))
    for name, run in sorted(runs.items()):
        ts, error = run_samples(run)
        values = [rmse_of(ts, error, r, w) for _, r, w in DEFINITIONS]
        lines.append(f"{name:16}" + "".join(f"{v:15.4f}" for v in values))
    return "\n".join(lines)


def rmse_figure(runs: dict[str, Path], path, record):
    """The RMSE definitions side by side for both controllers, under the default reading and
    without RISE's s(0) term, against the thesis's 0.2073 / 0.2072."""
    fig, ax = subplots(figsize=(7.5, 3.4))
    groups = [
        (base + suffix, f"{LABELS[base]}{text}")
        for suffix, text in (("", ""), ("_no_s0", ", no s(0) term"))
        for base in BASES
    ]
    groups = [g for g in groups if g[0] in runs]
    width = 0.8 / max(1, len(groups))
    hatches = {"": None, "_no_s0": "//"}
    for k, (name, label) in enumerate(groups):
        ts, error = run_samples(runs[name])
        values = [rmse_of(ts, error, r, w) for _, r, w in DEFINITIONS]
        base = name.removesuffix("_no_s0")
        hatch = hatches["_no_s0" if name.endswith("_no_s0") else ""]
        ax.bar(
            np.arange(len(DEFINITIONS)) + (k - (len(groups) - 1) / 2) * width,
            values,
            width,
            color=COLOURS[base],
            alpha=0.85,
            hatch=hatch,
            edgecolor="w",
            label=label,
        )
    _thesis_lines(ax, "rmse")
    ax.set_xticks(range(len(DEFINITIONS)), [label for label, *_ in DEFINITIONS], fontsize=8)
    ax.set_ylabel("RMSE [rad]")
    ax.set_title("RMSE definitions, 35 s runs (dashed: the thesis)", fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3, axis="y")
    return save(fig, path, provenance=record)


# The x axis and the colour of each Monte Carlo's figure.
MONTE_CARLO_AXES = {"monte_carlo": ("phi1", "phi0"), "monte_carlo_no_reset": ("kc", "v")}

# The vessel's RMSE (Section 4.4): its error components, the thesis's values.
VESSEL_COMPONENTS = {"(x, y, psi)": None, "(x, y)": [0, 1]}
VESSEL_THESIS = {"vessel_no_ndo": 2.38, "vessel_ndo": 0.81}
VESSEL_LENGTHS = (10.0, 20.0, 2 * np.pi / 0.2, 40.0, 62.8)


def vessel_table(runs: dict[str, Path]) -> str:
    """The vessel's RMSE over [0, T] for several T and both sets of error components."""
    lines = ["## Vessel RMSE over [0, T] (1 ms samples; the thesis: 2.38 without, 0.81 with)"]
    lines.append(
        f"{'run':15} {'errors':12}" + "".join(f"{f'T={t:.2f}':>10}" for t in VESSEL_LENGTHS)
    )
    for name, run in sorted(runs.items()):
        ts, error = run_samples(run)
        for label, components in VESSEL_COMPONENTS.items():
            e = error if components is None else error[:, components]
            values = [
                rmse_of(ts, e, "norm", (ts[0], t)) if t <= ts[-1] + 1e-9 else float("nan")
                for t in VESSEL_LENGTHS
            ]
            lines.append(f"{name:15} {label:12}" + "".join(f"{v:10.4f}" for v in values))
    return "\n".join(lines)


def vessel_figure(runs: dict[str, Path], path, record):
    """The vessel's RMSE over [0, T] against T, both error sets, the thesis's values dashed."""
    fig, ax = subplots(figsize=(6, 3.4))
    colours = {"vessel_no_ndo": "#1f77b4", "vessel_ndo": "#d62728"}
    styles = {"(x, y, psi)": "-", "(x, y)": ":"}
    for name, run in sorted(runs.items()):
        ts, error = run_samples(run)
        ends = np.linspace(2.0, ts[-1], 120)
        for label, components in VESSEL_COMPONENTS.items():
            e = error if components is None else error[:, components]
            curve = [rmse_of(ts, e, "norm", (ts[0], t)) for t in ends]
            ax.plot(ends, curve, styles[label], color=colours.get(name), label=f"{name}, {label}")
        if name in VESSEL_THESIS:
            ax.axhline(VESSEL_THESIS[name], color=colours.get(name), ls="--", lw=0.8)
    ax.axvline(2 * np.pi / 0.2, color="0.6", lw=0.6)
    ax.set_yscale("log")
    ax.set_xlabel("T [s] (grey: one revolution, 31.42 s)")
    ax.set_ylabel("RMSE over [0, T]")
    ax.set_title("Surface vessel (dashed: the thesis)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return save(fig, path, provenance=record)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("maps", type=Path)
    parser.add_argument("--figures", type=Path)
    args = parser.parse_args(argv)
    maps = load_maps(args.maps)
    for name, ds in maps.items():
        print(table(name, ds))
        print()
    runs = {
        p.name.removeprefix("run_"): p
        for p in args.maps.glob("run_*")
        if (p / "trajectory.nc").exists() and not p.name.startswith("run_vessel")
    }
    if maps:
        print(sensitivity(maps))
        print()
    if runs:
        print(rmse_table(runs))
    vessels = {p.name.removeprefix("run_"): p for p in args.maps.glob("run_vessel*")}
    vessels = {k: v for k, v in vessels.items() if (v / "trajectory.nc").exists()}
    if vessels:
        print()
        print(vessel_table(vessels))
    if args.figures is None:
        return
    args.figures.mkdir(parents=True, exist_ok=True)
    record = {
        "maps": {
            name: json.loads(ds.attrs.get("sweep_overrides", "[]")) for name, ds in maps.items()
        }
    }
    first = next(iter(maps.values()), None)
    if first is not None:
        record["git_commit"] = first.attrs.get("provenance_git_commit")
    one_at_a_time_figure(maps, args.figures / "table31_one_at_a_time.png", record)
    if "reset" in maps:
        reset_figure(maps["reset"], args.figures / "table31_reset.png", record)
    if "covariance0" in maps:
        covariance_figure(maps["covariance0"], args.figures / "table31_covariance0.png", record)
    for name, (x, colour) in MONTE_CARLO_AXES.items():
        if name in maps:
            path = args.figures / f"table31_{name}.png"
            monte_carlo_figure(maps[name], path, record, x=x, colour=colour)
    if runs:
        rmse_figure(runs, args.figures / "table31_rmse_definitions.png", record)
    if vessels:
        vessel_figure(vessels, args.figures / "vessel_rmse_length.png", record)


if __name__ == "__main__":
    main()
