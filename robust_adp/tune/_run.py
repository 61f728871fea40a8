"""The `robust-adp tune` run: read a spec, tune its base config's loop, write the run."""

import csv
import json
import math
import resource
import time
from pathlib import Path

import diffrax as dfx
import jax
import jax.numpy as jnp
import numpy as np
import tomli_w

from .._leaf_path import leaf_path
from ..config import ConfigError, apply_overrides
from ._objective import TERMS_DOC
from ._optimise import Iteration, TuneError, make_optimizer
from ._spec import read_tune_spec
from ._tune import Rollout, tune


def _raw_at(raw: dict, rollout: Rollout, values: dict) -> dict:
    """`raw` with the tuned leaves of `rollout.loop_at(values)` written in (config key paths
    are the loop's attribute paths; a whole leaf is written, so a scalar into a vector leaf
    and one element of a matrix both come out as the full array)."""
    loop = rollout.loop_at(values)
    overrides = []
    for path in rollout.paths:
        key = ".".join(path.attributes)
        overrides.append(f"{key}={json.dumps(np.asarray(leaf_path(loop, key).get(loop)).tolist())}")
    try:
        return apply_overrides(raw, overrides)
    except ConfigError as error:
        raise TuneError(f"writing the tuned config: {error}") from None


def _write_toml(raw: dict, path: Path, header: str) -> None:
    path.write_text(header + tomli_w.dumps(raw))


def _plot(history: list[Iteration], names: list[str], out: Path) -> None:
    from .._figures import save, subplots

    its = [h.iteration for h in history]
    fig, ax = subplots(figsize=(6, 3.5))
    ax.semilogy(its, [h.loss for h in history], "o-", ms=3)
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss")
    ax.grid(alpha=0.3)
    save(fig, out / "loss.png")
    fig, axes = subplots(len(names), 1, figsize=(6, 2 + 1.6 * len(names)), squeeze=False)
    for ax, name in zip(axes[:, 0], names, strict=True):
        ax.plot(its, [h.values[name] for h in history], "o-", ms=3)
        ax.set_ylabel(name, fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("iteration")
    save(fig, out / "parameters.png")


def _timed(compiled, *args, repeats=3):
    jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(repeats):
        began = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - began)
    return min(times)


def run_tune(spec_path, out_dir, *, overrides=(), iterations=None, echo=print) -> dict:
    """Run a tuning spec and write `out_dir`: `history.csv` (loss and every parameter per
    iteration, written as it goes), `best.toml` (the best config so far, rewritten on every
    improvement), `tuned.toml`, `initial.toml`, `result.json` (before/after metrics, status,
    costs) and `loss.png`, `parameters.png`. Returns the result dict. Every spec error is a
    one-line `TuneError` raised before anything is written."""
    spec, study = read_tune_spec(spec_path, list(overrides))
    if iterations is not None:
        spec = spec.model_copy(update={"iterations": iterations})
    optimizer = make_optimizer(spec.optimizer.name, spec.optimizer.settings())
    objective, aggregate = spec.objective.objective(), spec.objective.aggregate
    scenarios = spec.scenario_axes()
    rollout = Rollout(study.loop, spec.parameters(), study.sim, scenarios, spec.gradient)
    names = list(rollout.initial)
    sign_width = None
    if spec.sign_width is not None:
        sign_width = float(leaf_path(rollout.loop, "controller.sign_width").get(rollout.loop))
    echo(
        f"tune {spec.name}: {len(names)} parameter(s) {names}, {rollout.scenarios} scenario(s), "
        f"{spec.gradient} mode, {spec.optimizer.name} lr={spec.optimizer.learning_rate:g}"
        + ("" if sign_width is None else f", sgn smoothed to tanh(x / {sign_width:g})")
    )

    def terms(traj):
        return {**objective.terms(traj, study.metrics), "num_steps": traj.num_steps}

    began = time.perf_counter()
    forward = jax.jit(lambda v: rollout.map(terms, v, dfx.ForwardMode()))
    start = {n: jnp.asarray(v) for n, v in rollout.initial.items()}
    forward = forward.lower(start).compile()
    forward_compile = time.perf_counter() - began
    before = {k: np.asarray(v) for k, v in forward(start).items()}
    steps = int(np.max(before.pop("num_steps")))
    if not all(np.all(np.isfinite(v)) for v in before.values()):
        raise TuneError("the rollout fails at the initial values; check the base config runs")
    if objective.normalise:
        objective = objective.with_scale(before, aggregate)
    # "auto": a checkpoint for every step of the initial rollout with 50 % headroom, so the
    # backward pass recomputes (almost) nothing; memory is that many copies of the state.
    checkpoints = {"auto": int(1.5 * steps) + 64, "default": None}.get(
        spec.checkpoints, spec.checkpoints
    )
    initial_raw = _raw_at(study.raw, rollout, rollout.initial)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _write_toml(initial_raw, out / "initial.toml", "# the config the tuning started from\n")

    history_file = (out / "history.csv").open("w", newline="")
    writer = csv.writer(history_file)
    writer.writerow(
        ["iteration", "loss", *names, "gradient_norm", "step_scale", "rejected", "seconds"]
    )
    best = {"loss": math.inf}

    def on_iteration(it: Iteration) -> None:
        writer.writerow(
            [
                it.iteration,
                repr(it.loss),
                *(repr(it.values[n]) for n in names),
                repr(it.gradient_norm),
                it.step_scale,
                it.rejected,
                f"{it.seconds:.4f}",
            ]
        )
        history_file.flush()
        if it.loss < best["loss"]:
            best["loss"] = it.loss
            _write_toml(
                _raw_at(study.raw, rollout, it.values),
                out / "best.toml",
                f"# best so far: iteration {it.iteration}, loss {it.loss:.6g}\n",
            )
        shown = "  ".join(f"{n}={it.values[n]:.6g}" for n in names)
        extra = f"  ({it.rejected} non-finite step(s) halved)" if it.rejected else ""
        echo(f"  it {it.iteration:3d}  loss {it.loss:.6g}  {shown}  [{it.seconds:.2f} s]{extra}")

    echo(f"compiling the {spec.gradient}-mode gradient ...")
    try:
        result = tune(
            rollout.loop,
            rollout.parameters,
            objective,
            optimizer,
            sim=study.sim,
            metrics=study.metrics,
            scenarios=scenarios,
            aggregate=aggregate,
            gradient=spec.gradient,
            iterations=spec.iterations,
            checkpoints=checkpoints,
            rtol=spec.rtol,
            gtol=spec.gtol,
            patience=spec.patience,
            max_halvings=spec.max_halvings,
            callback=on_iteration,
        )
    finally:
        history_file.close()
    tuned_values = {n: jnp.asarray(v) for n, v in result.best.items()}
    after = {k: np.asarray(v) for k, v in forward(tuned_values).items()}
    after.pop("num_steps")

    report = {
        "name": spec.name,
        "status": result.status,
        "iterations": len(result.history) - 1,
        "gradient": spec.gradient,
        "checkpoints": checkpoints if spec.gradient == "reverse" else None,
        "sign_width": sign_width,
        "scenarios": rollout.scenarios,
        "initial_loss": result.initial_loss,
        "best_loss": result.best_loss,
        "reduction_factor": result.reduction,
        "rejected_steps": result.rejected,
        "initial": rollout.initial,
        "tuned": result.best,
        "terms": {k: TERMS_DOC[k] for k in objective.weights},
        "weights": objective.weights,
        "normalised_by": objective.scale,
        "before": {k: _summary(v) for k, v in before.items()},
        "after": {k: _summary(v) for k, v in after.items()},
        "seconds_per_iteration": float(np.median([h.seconds for h in result.history[1:]]))
        if len(result.history) > 1
        else None,
        "gradient_compile_seconds": result.compile_seconds,
        "forward_compile_seconds": forward_compile,
    }
    if spec.measure_cost:
        report.update(_costs(result, forward, tuned_values))
    report["peak_rss_bytes"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    _write_toml(
        _raw_at(study.raw, rollout, result.best),
        out / "tuned.toml",
        f"# tuned by robust-adp tune ({spec.name}): loss {result.initial_loss:.6g} -> "
        f"{result.best_loss:.6g} in {report['iterations']} iterations, {result.status}\n"
        + ("" if sign_width is None else f"# with sgn smoothed to width {sign_width:g}\n"),
    )
    (out / "result.json").write_text(json.dumps(report, indent=2) + "\n")
    _plot(result.history, names, out)
    echo(
        f"{result.status}: loss {result.initial_loss:.6g} -> {result.best_loss:.6g} "
        f"(x{result.reduction:.3g} lower) in {report['iterations']} iterations; "
        f"tuned config {out / 'tuned.toml'}"
    )
    for k in objective.weights:
        echo(f"  {k}: {report['before'][k]['mean']:.6g} -> {report['after'][k]['mean']:.6g}")
    return report


def _summary(values: np.ndarray) -> dict:
    return {"mean": float(np.mean(values)), "max": float(np.max(values))}


def _costs(result, forward, values) -> dict:
    """One gradient evaluation (the median accepted iteration: one gradient and an optax step)
    against one compiled forward rollout of the same scenarios, and compiled temporary memory."""
    t_forward = _timed(forward, values)
    t_gradient = float(np.median([h.seconds for h in result.history]))
    analysis = forward.memory_analysis()
    return {
        "forward_seconds": t_forward,
        "gradient_seconds": t_gradient,
        "gradient_cost_in_forward_rollouts": t_gradient / t_forward,
        "forward_temp_bytes": None if analysis is None else int(analysis.temp_size_in_bytes),
        "gradient_temp_bytes": result.temp_bytes,
    }
