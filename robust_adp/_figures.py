"""Figures in the spirit of the thesis's (Figures 3.1-3.5), from a run's dataset."""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _save(fig, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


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
    """Write the run's PNG figures to `out_dir`; returns their paths."""
    out_dir = Path(out_dir)
    t = dataset["time"].values
    written = []
    position = dataset["state.plant.q"].values
    reference = dataset["state.reference"].values
    n = position.shape[1]

    fig, axes = plt.subplots(1, n, figsize=(5 * n, 3.2))
    _per_channel(
        np.atleast_1d(axes),
        t,
        [(reference, "reference", "k--"), (position, "actual", "C0")],
        None,
        "q",
    )
    fig.suptitle("Tracking (cf. thesis Fig. 3.1)")
    _save(fig, path := out_dir / "tracking.png")
    written.append(path)

    fig, axes = plt.subplots(1, n, figsize=(5 * n, 3.2))
    error = dataset["signals.tracking_error"].values
    _per_channel(np.atleast_1d(axes), t, [(error, f"RMSE {metrics['rmse']:.4f}", "C3")], None, "e")
    fig.suptitle("Tracking errors (cf. thesis Fig. 3.2)")
    _save(fig, path := out_dir / "errors.png")
    written.append(path)

    fig, axes = plt.subplots(1, n, figsize=(5 * n, 3.2))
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
    _save(fig, path := out_dir / "estimate.png")
    written.append(path)

    ideal = np.asarray(metrics["ideal_weights"]) if "ideal_weights" in metrics else None
    for key, title, name in (
        ("state.learner.actor_weights", "Actor weights (cf. thesis Fig. 3.4)", "actor_weights.png"),
        (
            "state.learner.critic_weights",
            "Critic weights (cf. thesis Fig. 3.5)",
            "critic_weights.png",
        ),
    ):
        if key in dataset:
            fig, ax = plt.subplots(figsize=(7, 3.6))
            _weights(ax, t, dataset[key].values, ideal, title)
            _save(fig, path := out_dir / name)
            written.append(path)
    return written
