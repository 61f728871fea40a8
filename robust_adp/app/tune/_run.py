"""The `robust-adp tune` run: read a spec, tune its base config's loop, write the run."""

import csv
import io
import json
import math
import os
import resource
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import tomli_w

from ... import leaf_path, phases
from ...tune import TERMS_DOC, ForwardTerms, Iteration, Rollout, TuneError, make_optimizer, tune
from .._atomic import (
    Interrupted,
    LineLog,
    WriteFailed,
    atomic_files,
    remove_temporaries,
    write_text,
)
from .._provenance import provenance
from ..config import ConfigError, apply_overrides
from ._spec import read_tune_spec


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


def _relative_plugins(raw: dict, directory: Path) -> dict:
    """`raw` with its plugin files (absolute once read, `config.read_raw`) relative to
    `directory`, where the TOML is written: a run directory moved or shared with its plugins
    beside it still runs."""
    plugins = raw.get("plugins")
    if not isinstance(plugins, list):
        return raw
    here = Path(os.path.abspath(directory))
    relative = [
        os.path.relpath(p, here) if isinstance(p, str) and p.endswith(".py") else p for p in plugins
    ]
    return {**raw, "plugins": relative}


def _toml(raw: dict, header: str, record: dict, directory: Path) -> str:
    """The config `raw` as TOML after the comment `header` and the provenance `record` as a
    comment line `# provenance: {...}` (JSON), its plugin files relative to `directory`."""
    body = tomli_w.dumps(_relative_plugins(raw, directory))
    return header + f"# provenance: {json.dumps(record)}\n" + body


def _csv_line(row: list) -> str:
    line = io.StringIO()
    csv.writer(line).writerow(row)
    return line.getvalue()


def _loss_axis(ax, losses: list[float]) -> None:
    """A logarithmic loss axis where the loss spans a decade or more; within one, a linear
    axis with plain tick labels (`_figures.plain_ticks`; a log axis labels such a range
    `1.9975 x 10^0`)."""
    finite = [v for v in losses if v > 0 and math.isfinite(v)]
    if finite and max(finite) >= 10 * min(finite):
        ax.set_yscale("log")


def _mark_best(ax, best: Iteration, value: float) -> None:
    ax.axvline(best.iteration, color="0.6", lw=0.8, ls="--", zorder=0)
    ax.plot([best.iteration], [value], "*", ms=9, color="C3", label="best (tuned.toml)")


def _plot(history: list[Iteration], names: list[str], out: Path, stage, record: dict) -> None:
    from matplotlib.ticker import MaxNLocator

    from .._figures import save, subplots

    its = [h.iteration for h in history]
    best = min(history, key=lambda h: h.loss)
    fig, ax = subplots(figsize=(6, 3.5))
    ax.plot(its, [h.loss for h in history], "o-", ms=3)
    _loss_axis(ax, [h.loss for h in history])
    _mark_best(ax, best, best.loss)
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    save(fig, stage(out / "loss.png"), provenance=record)
    fig, axes = subplots(len(names), 1, figsize=(6, 2 + 1.6 * len(names)), squeeze=False)
    for ax, name in zip(axes[:, 0], names, strict=True):
        ax.plot(its, [h.values[name] for h in history], "o-", ms=3)
        _mark_best(ax, best, best.values[name])
        ax.set_xlabel("iteration")
        ax.set_ylabel(name, fontsize=8)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="best", fontsize=8)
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
    config so far, replaced atomically on every improvement, before the history line that
    reports it), `tuned.toml`, `initial.toml`, `result.json` (before/after metrics, status,
    the gradient check, costs) and `loss.png`, `parameters.png`; the TOML files name their
    plugin files relative to `out_dir`. Returns the result dict.

    Every spec error (a path, a bound, an initial value outside its bounds, an optimiser that
    cannot step) is a one-line `TuneError` raised before anything is compiled or written; a
    base config whose rollout fails at the initial values is one after the compile, still
    before anything is written. Then the files of an earlier run in `out_dir` are removed,
    so that it never mixes two runs. The final files (`tuned.toml`, `result.json`, the
    figures) appear together once the run has finished. On Ctrl-C, `_atomic.Interrupted`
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


# The relative disagreement of the first gradient with central differences beyond which a
# run says so (`GradientCheck`).
CHECK_TOLERANCE = 1e-2

# What each status says in the last line and in tuned.toml's header.
_STATUS = {
    "converged": "converged",
    "iterations": "iteration budget spent",
    "non_finite": "stopped where every halved step stayed non-finite",
    "interrupted": "interrupted",
}


def _sign_width_note(sign_width: float | None, smoothed: str, exact: str) -> str:
    """What a spec's `sign_width` makes of the controller's sgn: nothing where it sets none,
    `exact` where it sets 0 (no smoothing), else `smoothed` with the width."""
    if sign_width is None:
        return ""
    return exact if sign_width == 0 else smoothed.format(sign_width)


def _check_line(check, study, gradient: str, sign_width: float | None) -> str | None:
    """The line a `GradientCheck` gets: None where the gradient agrees."""
    if check is None or check.agrees:
        return None
    if check.skipped is not None:
        return f"gradient check skipped: {check.skipped}"
    where = check.disagreeing()
    at = f" (in {', '.join(where)})" if where else ""
    if sign_width is not None:  # the spec's, in place of the config's
        exact = sign_width == 0
    else:
        try:
            exact = float(leaf_path(study.loop, "controller.sign_width").get(study.loop)) == 0
        except ValueError:
            exact = False
    sim = study.sim
    tries = []
    if exact:
        tries.append("sign_width = 0.05 in the spec (the exact sgn has no derivative)")
    if sim.adaptive:
        if gradient == "forward":
            tries.append('gradient = "reverse"')
        tries.append("fixed steps (set = ['sim.adaptive=false', 'sim.dt=...'])")
        tries.append(f"a tighter sim.rtol (now {sim.rtol:g})")
    elif not exact:
        tries.append("a smaller sim.dt or a larger sign_width")
    return (
        f"gradient check: the {gradient}-mode gradient differs from central differences by "
        f"{check.disagreement:.2g} relative (tolerance {check.tolerance:g}){at}; "
        f"try {' or '.join(tries)}"
    )


def _run(spec, study, rollout, optimizer, scenarios, progress, echo) -> dict:
    objective, aggregate = spec.objective.objective(), spec.objective.aggregate
    out = progress.out
    record = provenance(seeds=spec.seeds())
    names = list(rollout.initial)
    sign_width = None
    if spec.sign_width is not None:
        sign_width = float(leaf_path(rollout.loop, "controller.sign_width").get(rollout.loop))
    echo(
        f"tune {spec.name}: {phases.count(len(names), 'parameter')} {names}, "
        f"{phases.count(rollout.scenarios, 'scenario')}, "
        f"{spec.gradient} mode, {spec.optimizer.name} lr={spec.optimizer.learning_rate:g}"
        + _sign_width_note(sign_width, ", sgn smoothed to tanh(x / {:g})", ", the exact sgn")
    )
    checkpoints, forward_compile, terms_at = None, None, None
    if spec.gradient == "reverse":
        checkpoints = {"default": None}.get(spec.checkpoints, spec.checkpoints)
    if spec.gradient == "reverse" and spec.checkpoints == "auto":
        # A checkpoint for every step of the initial rollout with 50 % headroom, so the
        # backward pass recomputes (almost) nothing; memory is that many copies of the state.
        # The count is part of the compiled gradient, so a forward rollout comes first.
        began = time.perf_counter()
        terms_at = ForwardTerms(rollout, objective, study.metrics)
        forward_compile = time.perf_counter() - began
        initial = terms_at(rollout.initial)
        checkpoints = int(1.5 * int(np.max(initial.pop("num_steps")))) + 64
        if not all(np.all(np.isfinite(v)) for v in initial.values()):
            raise TuneError("the rollout fails at the initial values; check the base config runs")
        if objective.normalise:
            objective = objective.with_scale(initial, aggregate)
    history = []

    def start_writing() -> None:
        """The run directory, once the first gradient is known: nothing is written before."""
        out.mkdir(parents=True, exist_ok=True)
        remove_temporaries(out)
        progress.started = True
        for name in TUNE_FILES:
            (out / name).unlink(missing_ok=True)
        write_text(
            out / "initial.toml",
            _toml(
                _raw_at(study.raw, rollout, rollout.initial),
                "# the config the tuning started from\n",
                record,
                out,
            ),
        )
        header = _csv_line(["iteration", "loss", *names, *_HISTORY_COLUMNS])
        history.append(LineLog(out / "history.csv", header))

    def record_best(it: Iteration) -> None:
        write_text(
            out / "best.toml",
            _toml(
                _raw_at(study.raw, rollout, it.values),
                f"# best so far: iteration {it.iteration}, loss {it.loss:.6g}\n",
                record,
                out,
            ),
        )
        progress.best = it

    def record_history(it: Iteration) -> None:
        history[0].append(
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

    def on_iteration(it: Iteration) -> None:
        if it.iteration == 0:
            start_writing()
            line = _check_line(it.check, study, spec.gradient, sign_width)
            if line is not None:
                echo(line)
        # best.toml before the history line that reports it: after a kill between the two,
        # best.toml is not behind history.csv.
        if progress.best is None or it.loss < progress.best.loss:
            record_best(it)
        record_history(it)
        shown = "  ".join(f"{n}={it.values[n]:.6g}" for n in names)
        extra = f"  ({it.rejected} non-finite step(s) halved)" if it.rejected else ""
        echo(f"  it {it.iteration:3d}  loss {it.loss:.6g}  {shown}  [{it.seconds:.2f} s]{extra}")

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
            check_tolerance=CHECK_TOLERANCE if spec.gradient_check else None,
        )
    finally:
        if history:
            history[0].close()
    if result.status == "interrupted":  # `minimise` stops its loop on Ctrl-C
        raise KeyboardInterrupt
    phases.enter("writing", str(out))
    objective = result.loss.objective_with_scale()

    def terms(iteration: Iteration) -> dict:
        return {k: v for k, v in iteration.aux.items() if k != "num_steps"}

    before, after = terms(result.history[0]), terms(result.best_iteration)
    check = result.history[0].check
    iterations = len(result.history) - 1
    report = {
        "name": spec.name,
        "provenance": record,
        "status": result.status,
        "iterations": iterations,
        "gradient": spec.gradient,
        "checkpoints": checkpoints if spec.gradient == "reverse" else None,
        "sign_width": sign_width,
        "scenarios": rollout.scenarios,
        "initial_loss": result.initial_loss,
        "best_loss": result.best_loss,
        "best_iteration": result.best_iteration.iteration,
        "reduction_factor": result.reduction,
        "rejected_steps": result.rejected,
        "initial": rollout.initial,
        "tuned": result.best,
        "terms": {k: TERMS_DOC[k] for k in objective.weights},
        "weights": objective.weights,
        "normalised_by": objective.scale if spec.objective.normalise else None,
        "before": {k: _summary(v) for k, v in before.items()},
        "after": {k: _summary(v) for k, v in after.items()},
        "gradient_check": None if check is None else _check_report(check),
        "seconds_per_iteration": float(np.median([h.seconds for h in result.history[1:]]))
        if len(result.history) > 1
        else None,
        "first_iteration_seconds": result.history[0].seconds,
        "gradient_compile_seconds": result.compile_seconds,
        "forward_compile_seconds": forward_compile,
    }
    if spec.measure_cost:
        if terms_at is None:
            terms_at = ForwardTerms(rollout, objective, study.metrics)
        report.update(_costs(result, terms_at.prepared, terms_at.args(rollout.initial)))
    report["peak_rss_bytes"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    status = _STATUS.get(result.status, result.status)
    tuned = _toml(
        _raw_at(study.raw, rollout, result.best),
        f"# tuned by robust-adp tune ({spec.name}): loss {result.initial_loss:.6g} -> "
        f"{result.best_loss:.6g} at iteration {report['best_iteration']} of "
        f"{phases.count(iterations, 'iteration')} ({status})\n"
        + _sign_width_note(
            sign_width, "# with sgn smoothed to width {:g}\n", "# with the exact sgn\n"
        ),
        record,
        out,
    )
    with atomic_files() as stage:
        _plot(result.history, names, out, stage, record)
        stage(out / "result.json").write_text(json.dumps(report, indent=2) + "\n")
        stage(out / "tuned.toml").write_text(tuned)
    echo(
        f"{status}: loss {result.initial_loss:.6g} -> {result.best_loss:.6g} "
        f"(x{result.reduction:.3g} lower) in {phases.count(iterations, 'iteration')}, "
        f"best at iteration {report['best_iteration']}; tuned config {out / 'tuned.toml'}"
    )
    for k in objective.weights:
        echo(f"  {k}: {report['before'][k]['mean']:.6g} -> {report['after'][k]['mean']:.6g}")
    return report


def _check_report(check) -> dict:
    """A `GradientCheck` as JSON values for result.json."""
    return {
        "agrees": check.agrees,
        "tolerance": check.tolerance,
        "step": check.step,
        "direction": check.direction,
        "gradient_along_direction": check.along_direction,
        "central_difference": check.central_difference,
        "disagreement": check.disagreement,
        "by_parameter": {k: list(v) for k, v in check.by_parameter.items()},
        "disagreeing": check.disagreeing(),
        "skipped": check.skipped,
    }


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
