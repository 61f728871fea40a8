"""Figures in the spirit of the thesis's (Figures 3.1-3.5), from a run's dataset."""

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure


def subplots(nrows: int = 1, ncols: int = 1, *, figsize, squeeze: bool = True):
    """A figure and its axes without pyplot: no backend is selected and no figure is kept in
    pyplot's registry, so writing figures leaves a user's matplotlib state alone."""
    figure = Figure(figsize=figsize)
    return figure, figure.subplots(nrows, ncols, squeeze=squeeze)


def save(fig: Figure, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def _per_channel(ax_row, t, series, labels, ylabel):
    for k, ax in enumerate(ax_row):
        for values, label, style in series:
            ax.plot(t, values[:, k], style, label=label, lw=1)
        ax.set_xlabel("t [s]")
        ax.set_ylabel(f"{ylabel} {k + 1}")
        ax.grid(alpha=0.3)
    ax_row[0].legend(loc="best", fontsize=8)


def _weights(ax, t, weights, ideal, title):
    for k in range(weights.shape[1]):
        (line,) = ax.plot(t, weights[:, k], lw=1, label=f"W{k + 1}")
        if ideal is not None:
            ax.axhline(ideal[k], color=line.get_color(), ls=":", lw=0.8)
    ax.set_title(title + ("  (dotted: ideal W)" if ideal is not None else ""))
    ax.set_xlabel("t [s]")
    ax.grid(alpha=0.3)
    ax.legend(ncol=4, fontsize=7, loc="best")


def plot_run(dataset, metrics: dict, out_dir: Path) -> list[Path]:
    """Write the run's PNG figures to `out_dir`; returns their paths. The thesis-style
    figures need a pose `state.plant.eta` (vessel) or coordinates `state.plant.q` with a
    reference of the same size (Euler-Lagrange); any other plant gets the errors, the plant
    input and the weights."""
    if "state.plant.eta" in dataset:
        return plot_vessel_run(dataset, metrics, out_dir)
    if "state.plant.q" in dataset and (
        dataset["state.plant.q"].shape == dataset["state.reference"].shape
    ):
        return plot_arm_run(dataset, metrics, out_dir)
    return plot_generic_run(dataset, metrics, out_dir)


def plot_generic_run(dataset, metrics: dict, out_dir: Path) -> list[Path]:
    """The tracking error and the plant input per channel, and the learner's weights."""
    out_dir = Path(out_dir)
    t = dataset["time"].values
    written = []
    for key, name, title in (
        ("signals.tracking_error", "errors.png", f"Tracking errors (RMSE {metrics['rmse']:.4g})"),
        ("signals.plant_input", "input.png", "Plant input"),
    ):
        values = dataset[key].values.reshape(t.shape[0], -1)
        n = values.shape[1]
        fig, axes = subplots(1, n, figsize=(5 * n, 3.2), squeeze=False)
        label = key.split(".")[-1].replace("_", " ")
        _per_channel(axes[0], t, [(values, label, "C0")], None, label)
        fig.suptitle(title)
        save(fig, path := out_dir / name)
        written.append(path)
    ideal = np.asarray(metrics["ideal_weights"]) if "ideal_weights" in metrics else None
    numbers = {"actor_weights.png": "actor", "critic_weights.png": "critic"}
    return written + _weight_figures(dataset, t, ideal, numbers, out_dir)


def _weight_figures(dataset, t, ideal, figure_numbers, out_dir):
    written = []
    for key, title, name in (
        ("state.learner.actor_weights", "Actor weights", "actor_weights.png"),
        ("state.learner.critic_weights", "Critic weights", "critic_weights.png"),
    ):
        if key in dataset:
            fig, ax = subplots(figsize=(7, 3.6))
            _weights(ax, t, dataset[key].values, ideal, f"{title} ({figure_numbers[name]})")
            save(fig, path := out_dir / name)
            written.append(path)
    return written


def rmse_length_figure(curves: dict, path: Path, marks: dict | None = None) -> Path:
    """RMSE (3.44) of the first T seconds against T, one curve per run."""
    fig, ax = subplots(figsize=(6.5, 3.6))
    for label, (t, values) in curves.items():
        ax.plot(t[1:], values[1:], lw=1.2, label=label)
    for label, value in (marks or {}).items():
        ax.axhline(value, ls=":", color="k", lw=0.8)
        ax.annotate(label, (ax.get_xlim()[1], value), ha="right", va="bottom", fontsize=8)
    ax.set_xlabel("run length T [s]")
    ax.set_ylabel("RMSE over [0, T]")
    ax.set_yscale("log")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title("RMSE depends on the run length")
    save(fig, path)
    return path


def plot_vessel_run(dataset, metrics: dict, out_dir: Path) -> list[Path]:
    """Figures in the spirit of the thesis's Figures 4.2-4.6."""
    out_dir = Path(out_dir)
    t = dataset["time"].values
    eta = dataset["state.plant.eta"].values
    eta_d = dataset["state.reference"].values
    written = []
    labels = ["x [m]", "y [m]", "psi [rad]"]

    fig, axes = subplots(1, 3, figsize=(14, 3.2))
    for k, ax in enumerate(axes):
        ax.plot(t, eta_d[:, k], "k--", lw=1, label="reference")
        ax.plot(t, eta[:, k], "C0", lw=1, label="actual")
        ax.set_xlabel("t [s]")
        ax.set_ylabel(labels[k])
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Tracking per axis (cf. thesis Figs. 4.2-4.3)")
    save(fig, path := out_dir / "tracking.png")
    written.append(path)

    fig, ax = subplots(figsize=(5, 5))
    ax.plot(eta_d[:, 0], eta_d[:, 1], "k--", lw=1, label="reference")
    ax.plot(eta[:, 0], eta[:, 1], "C0", lw=1, label="vessel")
    ax.plot(eta[0, 0], eta[0, 1], "C0o", ms=4)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Planar path (cf. thesis Fig. 4.4)")
    save(fig, path := out_dir / "path.png")
    written.append(path)

    fig, axes = subplots(1, 3, figsize=(14, 3.2))
    error = dataset["signals.tracking_error"].values
    for k, ax in enumerate(axes):
        ax.plot(t, error[:, k], "C3", lw=1)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("e " + labels[k])
        ax.grid(alpha=0.3)
    fig.suptitle(f"Tracking errors e_eta (RMSE {metrics['rmse']:.4f})")
    save(fig, path := out_dir / "errors.png")
    written.append(path)

    fig, axes = subplots(1, 3, figsize=(14, 3.2))
    delta = dataset["signals.disturbance"].values
    estimate = dataset["signals.disturbance_estimate"].values
    for k, ax in enumerate(axes):
        ax.plot(t, delta[:, k], "k", lw=1, label="true Delta")
        if "observer_convergence_time" in metrics:
            ax.plot(t, estimate[:, k], "C1--", lw=1, label="NDO estimate")
        ax.set_xlabel("t [s]")
        ax.set_ylabel(f"Delta {k + 1}")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.suptitle("Disturbance and its estimate (cf. thesis Fig. 4.5)")
    save(fig, path := out_dir / "disturbance.png")
    written.append(path)

    samples = dataset["sample.tracking_error"].values
    components = metrics.get("rmse_error_components")
    if components is not None:
        samples = samples[:, components]
    curve = np.sqrt(np.cumsum(np.sum(samples**2, axis=1)) / np.arange(1, samples.shape[0] + 1))
    written.append(
        rmse_length_figure(
            {"this run": (dataset["sample_time"].values, curve)}, out_dir / "rmse_vs_length.png"
        )
    )
    numbers = {"actor_weights.png": "cf. thesis Fig. 4.6", "critic_weights.png": "cf. Fig. 4.6"}
    return written + _weight_figures(dataset, t, None, numbers, out_dir)


def plot_arm_run(dataset, metrics: dict, out_dir: Path) -> list[Path]:
    """Figures in the spirit of the thesis's Figures 3.1-3.5."""
    out_dir = Path(out_dir)
    t = dataset["time"].values
    written = []
    position = dataset["state.plant.q"].values
    reference = dataset["state.reference"].values
    n = position.shape[1]

    fig, axes = subplots(1, n, figsize=(5 * n, 3.2))
    _per_channel(
        np.atleast_1d(axes),
        t,
        [(reference, "reference", "k--"), (position, "actual", "C0")],
        None,
        "q",
    )
    fig.suptitle("Tracking (cf. thesis Fig. 3.1)")
    save(fig, path := out_dir / "tracking.png")
    written.append(path)

    fig, axes = subplots(1, n, figsize=(5 * n, 3.2))
    error = dataset["signals.tracking_error"].values
    _per_channel(np.atleast_1d(axes), t, [(error, f"RMSE {metrics['rmse']:.4f}", "C3")], None, "e")
    fig.suptitle("Tracking errors (cf. thesis Fig. 3.2)")
    save(fig, path := out_dir / "errors.png")
    written.append(path)

    fig, axes = subplots(1, n, figsize=(5 * n, 3.2))
    estimate = dataset["signals.robust_term"].values
    target = dataset["signals.lumped_uncertainty"].values
    _per_channel(
        np.atleast_1d(axes),
        t,
        [(target, "true f + d", "k"), (estimate, "RISE estimate", "C1--")],
        None,
        "f + d",
    )
    fig.suptitle("Estimate of the uncertainty and disturbance (cf. thesis Fig. 3.3)")
    save(fig, path := out_dir / "estimate.png")
    written.append(path)

    ideal = np.asarray(metrics["ideal_weights"]) if "ideal_weights" in metrics else None
    numbers = {"actor_weights.png": "cf. thesis Fig. 3.4", "critic_weights.png": "cf. Fig. 3.5"}
    return written + _weight_figures(dataset, t, ideal, numbers, out_dir)
