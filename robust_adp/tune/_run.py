"""The `robust-adp tune` run: read a spec, tune its base config's loop, write the run."""

import csv
import io
import json
import resource
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import tomli_w

from .._atomic import (
    Interrupted,
    LineLog,
    WriteFailed,
    atomic_files,
    remove_temporaries,
    write_text,
)
from .._leaf_path import leaf_path
from .._provenance import provenance
from ..config import ConfigError, apply_overrides
from ._objective import TERMS_DOC
from ._optimise import Iteration, TuneError, make_optimizer
from ._spec import read_tune_spec
from ._tune import ForwardTerms, Rollout, tune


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


# Every file of a tuning run directory: a new run removes those of an earlier one first.
TUNE_FILES = (
    "initial.toml",
    "history.csv",
    "best.toml",
    "tuned.toml",
    "result.json",
    "loss.png",
    "parameters.png",
)
_HISTORY_COLUMNS = ("gradient_norm", "step_scale", "rejected", "seconds")


def _toml(raw: dict, header: str, record: dict) -> str:
    """The config `raw` as TOML after the comment `header` and the provenance `record` as a
    comment line `# provenance: {...}` (JSON)."""
    return header + f"# provenance: {json.dumps(record)}\n" + tomli_w.dumps(raw)


def _csv_line(row: list) -> str:
    line = io.StringIO()
    csv.writer(line).writerow(row)
    return line.getvalue()


def _plot(history: list[Iteration], names: list[str], out: Path, stage, record: dict) -> None:
    from matplotlib.ticker import MaxNLocator

    from .._figures import save, subplots

    its = [h.iteration for h in history]
    fig, ax = subplots(figsize=(6, 3.5))
    ax.semilogy(its, [h.loss for h in history], "o-", ms=3)
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.grid(alpha=0.3)
    save(fig, stage(out / "loss.png"), provenance=record)
    fig, axes = subplots(len(names), 1, figsize=(6, 2 + 1.6 * len(names)), squeeze=False)
    for ax, name in zip(axes[:, 0], names, strict=True):
        ax.plot(its, [h.values[name] for h in history], "o-", ms=3)
        ax.set_xlabel("iteration")
        ax.set_ylabel(name, fontsize=8)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
    save(fig, stage(out / "parameters.png"), provenance=record)


def _timed(compiled, *args, repeats=3):
    jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(repeats):
        began = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - began)
    return min(times)


def _rollout(study, spec, scenarios) -> Rollout:
    """The spec's `Rollout`, every parameter resolved and checked (`TuneParameter.check`: an
    initial value, given or the base config's, inside its bounds)."""
    try:
        rollout = Rollout(study.loop, spec.parameters(), study.sim, scenarios, spec.gradient)
    except TuneError:
        raise
    except ValueError as error:
        raise TuneError(f"param: {str(error).strip().splitlines()[0]}") from None
    for parameter in rollout.parameters:
        parameter.check()
    return rollout


def _check_optimizer(optimizer, count: int) -> None:
    """One optax step at zero, so that an optimiser that cannot step on a gradient alone
    (`lbfgs` wants its line search's value function) is refused before anything compiles."""
    zero = jnp.zeros(count)
    try:
        optimizer.update(zero, optimizer.init(zero), zero)
    except TypeError as error:
        raise TuneError(f"optimizer: cannot step with this optimiser ({error})") from None


class _Progress:
    """What a tuning run has written to its directory so far, to report on an interrupt."""

    def __init__(self, out: Path):
        self.out = out
        self.started = False
        self.iterations = 0
        self.best: Iteration | None = None

    def kept(self) -> str:
        if not self.started:
            return f"{self.out} unchanged"
        if self.best is None:
            return f"{self.out} keeps initial.toml and history.csv, no iteration yet"
        return (
            f"{self.out} keeps history.csv (iterations 0 to {self.iterations}) and best.toml "
            f"(loss {self.best.loss:.6g} at iteration {self.best.iteration}); "
            "no tuned.toml written"
        )


def run_tune(spec_path, out_dir, *, overrides=(), iterations=None, echo=print) -> dict:
    """Run a tuning spec and write `out_dir`: `history.csv` (loss and every parameter per
    iteration, one whole line appended and synced per iteration), `best.toml` (the best
    config so far, replaced atomically on every improvement), `tuned.toml`, `initial.toml`,
    `result.json` (before/after metrics, status, costs) and `loss.png`, `parameters.png`.
    Returns the result dict.

    Every spec error (a path, a bound, an initial value outside its bounds, an optimiser that
    cannot step) is a one-line `TuneError` raised before anything is compiled or written; a
    base config whose rollout fails at the initial values is one after the forward compile,
    still before anything is written. Then the files of an earlier run in `out_dir` are
    removed, so that it never mixes two runs. The final files (`tuned.toml`, `result.json`,
    the figures) appear together once the run has finished. On Ctrl-C, `_atomic.Interrupted`
    says what the directory keeps."""
    spec, study = read_tune_spec(spec_path, list(overrides))
    if iterations is not None:
        spec = spec.model_copy(update={"iterations": iterations})
    optimizer = make_optimizer(spec.optimizer.name, spec.optimizer.settings())
    scenarios = spec.scenario_axes()
    rollout = _rollout(study, spec, scenarios)
    _check_optimizer(optimizer, len(rollout.parameters))
    progress = _Progress(Path(out_dir))
    try:
        result = _run(spec, study, rollout, optimizer, scenarios, progress, echo)
    except KeyboardInterrupt:
        raise Interrupted(progress.kept()) from None
    except WriteFailed as error:  # the disk refused a write: say what is kept, as on Ctrl-C
        raise error.keeping(progress.kept()) from None
    return result


def _run(spec, study, rollout, optimizer, scenarios, progress, echo) -> dict:
    objective, aggregate = spec.objective.objective(), spec.objective.aggregate
    out = progress.out
    record = provenance(seeds=spec.seeds())
    names = list(rollout.initial)
    sign_width = None
    if spec.sign_width is not None:
        sign_width = float(leaf_path(rollout.loop, "controller.sign_width").get(rollout.loop))
    echo(
        f"tune {spec.name}: {len(names)} parameter(s) {names}, {rollout.scenarios} scenario(s), "
        f"{spec.gradient} mode, {spec.optimizer.name} lr={spec.optimizer.learning_rate:g}"
        + ("" if sign_width is None else f", sgn smoothed to tanh(x / {sign_width:g})")
    )

    # The terms of the unscaled objective: its scale is set from them below.
    began = time.perf_counter()
    terms_at = ForwardTerms(rollout, objective, study.metrics)
    forward_compile = time.perf_counter() - began
    before = terms_at(rollout.initial)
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
    out.mkdir(parents=True, exist_ok=True)
    remove_temporaries(out)
    progress.started = True
    for name in TUNE_FILES:
        (out / name).unlink(missing_ok=True)
    write_text(
        out / "initial.toml",
        _toml(initial_raw, "# the config the tuning started from\n", record),
    )
    header = _csv_line(["iteration", "loss", *names, *_HISTORY_COLUMNS])
    history = LineLog(out / "history.csv", header)

    def on_iteration(it: Iteration) -> None:
        history.append(
            _csv_line(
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
        )
        progress.iterations = it.iteration
        if progress.best is None or it.loss < progress.best.loss:
            write_text(
                out / "best.toml",
                _toml(
                    _raw_at(study.raw, rollout, it.values),
                    f"# best so far: iteration {it.iteration}, loss {it.loss:.6g}\n",
                    record,
                ),
            )
            progress.best = it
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
        history.close()
    if result.status == "interrupted":  # `minimise` stops its loop on Ctrl-C
        raise KeyboardInterrupt
    after = terms_at(result.best)
    after.pop("num_steps")

    report = {
        "name": spec.name,
        "provenance": record,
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
        report.update(_costs(result, terms_at.prepared, terms_at.args(rollout.initial)))
    report["peak_rss_bytes"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    tuned = _toml(
        _raw_at(study.raw, rollout, result.best),
        f"# tuned by robust-adp tune ({spec.name}): loss {result.initial_loss:.6g} -> "
        f"{result.best_loss:.6g} in {report['iterations']} iterations, {result.status}\n"
        + ("" if sign_width is None else f"# with sgn smoothed to width {sign_width:g}\n"),
        record,
    )
    with atomic_files() as stage:
        _plot(result.history, names, out, stage, record)
        stage(out / "result.json").write_text(json.dumps(report, indent=2) + "\n")
        stage(out / "tuned.toml").write_text(tuned)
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


def _costs(result, forward, args) -> dict:
    """One gradient evaluation (the median accepted iteration: one gradient and an optax step)
    against one compiled forward rollout of the same scenarios, and compiled temporary memory."""
    t_forward = _timed(forward, *args)
    t_gradient = float(np.median([h.seconds for h in result.history]))
    analysis = forward.compiled.memory_analysis()
    return {
        "forward_seconds": t_forward,
        "gradient_seconds": t_gradient,
        "gradient_cost_in_forward_rollouts": t_gradient / t_forward,
        "forward_temp_bytes": None if analysis is None else int(analysis.temp_size_in_bytes),
        "gradient_temp_bytes": result.temp_bytes,
    }
