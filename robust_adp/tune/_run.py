"""Tuning a study config from a spec: build the rollout loss, optimise, write the run."""

import csv
import json
import math
import resource
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import tomli_w

from .._simulate import simulate
from ..config import ConfigError, build_loop, build_settings, ideal_weights, validate
from ..sweep._directions import affine_directions
from ..sweep._spec import SpecError, SweepSpec, _get, expand, set_value
from ._objective import TERMS_DOC, rollout_terms
from ._optimise import ADJOINTS, Iteration, Parameter, TuneError, make_optimizer, tune
from ._spec import TuneSpec, read_tune_spec


class ConfigRollout:
    """The loss of a tuning spec as a function of the tuned values.

    Each scenario's loop is built from its config; a tuned value enters as
    `leaves = leaves(initial) + (value - initial) * direction`, with the affine direction of
    its config path (`affine_directions`), so the rollout is differentiable in it. Scenarios
    run under `vmap` (`lax.map` for loops with events, whose lanes vmap would tie together).
    """

    def __init__(self, spec: TuneSpec, base: dict):
        self.spec = spec
        self.names = [p.name or p.path for p in spec.param]
        self.paths = {p.name or p.path: p.path for p in spec.param}
        base = self._with_sign_width(base)
        self.base_raw = base
        initial = {}
        for p in spec.param:
            name = p.name or p.path
            if p.path.split(".")[0] in ("sim", "metrics", "study", "description"):
                raise SpecError(f"param {name!r}: {p.path} is not a parameter of the loop")
            current = np.asarray(_get(base, p.path), dtype=float)
            if current.ndim > 1:
                raise SpecError(f"param {name!r}: a matrix; tune one element ({p.path}.0.0)")
            if p.initial is not None:
                initial[name] = float(p.initial)
            elif current.ndim == 0 or np.all(current == current.ravel()[0]):
                initial[name] = float(current.ravel()[0])
            else:
                raise SpecError(
                    f"param {name!r}: {p.path} has different elements; tune one "
                    f"(e.g. {p.path}.0) or give `initial`"
                )
        self.initial = initial
        for name, value in initial.items():
            base = set_value(base, self.paths[name], value)
        self.start_raw = base
        if spec.scenarios is None:
            raws = [base]
        else:
            sweep = SweepSpec(
                name=spec.name,
                base="",
                axis=spec.scenarios.axis,
                monte_carlo=spec.scenarios.monte_carlo,
            )
            for n in self.names:
                if n in [a.name or a.path for a in spec.scenarios.axis]:
                    raise SpecError(f"scenarios: {n!r} is both tuned and a scenario axis")
            raws = [v.raw for v in expand(sweep, {"base": base})]
        self.scenario_raws = raws
        try:
            configs = [validate(r) for r in raws]
        except ConfigError as error:
            raise SpecError(f"scenario: {error}") from None
        self.config = configs[0]
        loops = [build_loop(c) for c in configs]
        directions = [affine_directions(r, self.paths, initial) for r in raws]
        self.has_events = loops[0].has_events
        dynamic, self.static = eqx.partition(loops, eqx.is_array)
        self.dynamic = jax.tree.map(lambda *xs: jnp.stack(xs), *dynamic)
        self.static = self.static[0]
        self.directions = jax.tree.map(lambda *xs: jnp.stack(xs), *directions)
        self.scenarios = len(raws)
        sim = self.config.sim
        settings = build_settings(sim)
        if spec.gradient == "forward":
            settings = settings.without_reverse_mode()
        self.sim = (sim.t0, sim.t1, settings, sim.sample_dt)
        ideal = ideal_weights(self.config)
        self.ideal = None if ideal is None else jnp.asarray(ideal)
        components = self.config.metrics.error_components
        self.components = None if components is None else np.asarray(components)
        self.weights = spec.objective.weights()
        for term in self.weights:
            if term.endswith("weight_error") and self.ideal is None:
                raise SpecError(f"objective.{term}: the base config has no ideal weights")
            if term == "observer_error" and configs[0].observer.kind == "none":
                raise SpecError("objective.observer_error: the base config has no observer")
        self.scale = dict.fromkeys(self.weights, 1.0)

    def _with_sign_width(self, raw: dict) -> dict:
        """Sets `controller.sign_width` where the controller has an sgn (RISE, TV-RISE)."""
        try:
            config = validate(raw)
        except ConfigError as error:
            raise SpecError(f"base: {error}") from None
        self.uses_sign = hasattr(config.controller, "sign_width")
        if not self.uses_sign:
            return raw
        return set_value(raw, "controller.sign_width", self.spec.sign_width)

    def terms(self, values: dict, adjoint) -> dict:
        """Every weighted term per scenario, `(scenarios,)` each."""
        t0, t1, settings, sample_dt = self.sim
        delta = jnp.stack([values[n] - self.initial[n] for n in self.names])

        def one(dynamic, directions):
            moved = jax.tree.map(
                lambda leaf, d: leaf + jnp.tensordot(delta, d, axes=1), dynamic, directions
            )
            traj = simulate(
                eqx.combine(moved, self.static),
                t1,
                t0=t0,
                settings=settings,
                sample_dt=sample_dt,
                output_dt=t1 - t0,
                adjoint=adjoint,
            )
            return rollout_terms(traj, list(self.weights), self.components, self.ideal)

        if self.has_events:
            return jax.lax.map(lambda args: one(*args), (self.dynamic, self.directions))
        return jax.vmap(one)(self.dynamic, self.directions)

    def loss_of_terms(self, terms: dict) -> jax.Array:
        per_scenario = sum(w * terms[k] / self.scale[k] for k, w in self.weights.items())
        if self.spec.objective.aggregate == "max":
            return jnp.max(per_scenario)
        return jnp.mean(per_scenario)

    def __call__(self, values: dict, adjoint) -> jax.Array:
        return self.loss_of_terms(self.terms(values, adjoint))

    def parameters(self) -> dict[str, Parameter]:
        out = {}
        for p in self.spec.param:
            name = p.name or p.path
            out[name] = Parameter(
                initial=self.initial[name],
                lower=-math.inf if p.lower is None else p.lower,
                upper=math.inf if p.upper is None else p.upper,
                log=p.log,
            )
        return out

    def tuned_raw(self, values: dict) -> dict:
        raw = self.base_raw
        for name, value in values.items():
            raw = set_value(raw, self.paths[name], value)
        return raw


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
    improvement), `tuned.toml`, `result.json` (before/after metrics, status, costs) and
    `loss.png`, `parameters.png`. Returns the result dict."""
    spec, base = read_tune_spec(spec_path, list(overrides))
    if iterations is not None:
        spec = spec.model_copy(update={"iterations": iterations})
    rollout = ConfigRollout(spec, base)
    optimizer = make_optimizer(spec.optimizer.name, spec.optimizer.settings())
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = rollout.names
    sign_note = (
        f"sgn smoothed to tanh(x / {spec.sign_width:g})"
        if rollout.uses_sign
        else "no sgn in this loop"
    )
    echo(
        f"tune {spec.name}: {len(names)} parameter(s) {names}, {rollout.scenarios} scenario(s), "
        f"{spec.gradient} mode, {spec.optimizer.name} lr={spec.optimizer.learning_rate:g}, "
        f"{sign_note}"
    )
    _write_toml(rollout.start_raw, out / "initial.toml", "# the config the tuning started from\n")

    forward_adjoint = ADJOINTS["forward"](None)
    terms_fn = jax.jit(lambda v: rollout.terms(v, forward_adjoint))
    began = time.perf_counter()
    start_values = {n: jnp.asarray(v) for n, v in rollout.initial.items()}
    forward = terms_fn.lower(start_values).compile()
    forward_compile = time.perf_counter() - began
    before = {k: np.asarray(v) for k, v in forward(start_values).items()}
    steps = int(np.max(before.pop("num_steps")))
    # "auto": a checkpoint for every step of the initial rollout with 50 % headroom, so the
    # backward pass recomputes (almost) nothing; memory is that many copies of the state.
    checkpoints = {"auto": int(1.5 * steps) + 64, "default": None}.get(
        spec.checkpoints, spec.checkpoints
    )
    if not all(np.all(np.isfinite(v)) for v in before.values()):
        raise TuneError("the rollout fails at the initial values; check the base config runs")
    if spec.objective.normalise:
        rollout.scale = {
            k: float(np.max(v)) if spec.objective.aggregate == "max" else float(np.mean(v))
            for k, v in before.items()
        }
        if any(s == 0 for s in rollout.scale.values()):
            raise SpecError("objective.normalise: a term is zero at the initial values")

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
                rollout.tuned_raw(it.values),
                out / "best.toml",
                f"# best so far: iteration {it.iteration}, loss {it.loss:.6g}\n",
            )
        shown = "  ".join(f"{n}={it.values[n]:.6g}" for n in names)
        extra = f"  ({it.rejected} non-finite step(s) halved)" if it.rejected else ""
        echo(f"  it {it.iteration:3d}  loss {it.loss:.6g}  {shown}  [{it.seconds:.2f} s]{extra}")

    echo(f"compiling the {spec.gradient}-mode gradient ...")
    try:
        result = tune(
            rollout,
            rollout.parameters(),
            optimizer=optimizer,
            iterations=spec.iterations,
            gradient=spec.gradient,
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
        "sign_width": spec.sign_width if rollout.uses_sign else None,
        "scenarios": rollout.scenarios,
        "initial_loss": result.initial_loss,
        "best_loss": result.best_loss,
        "reduction_factor": result.reduction,
        "rejected_steps": result.rejected,
        "initial": rollout.initial,
        "tuned": result.best,
        "terms": {k: TERMS_DOC[k] for k in rollout.weights},
        "weights": rollout.weights,
        "normalised_by": rollout.scale if spec.objective.normalise else None,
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
        rollout.tuned_raw(result.best),
        out / "tuned.toml",
        f"# tuned by robust-adp tune ({spec.name}): loss {result.initial_loss:.6g} -> "
        f"{result.best_loss:.6g} in {report['iterations']} iterations, {result.status}\n"
        + (f"# with sgn smoothed to width {spec.sign_width:g}\n" if rollout.uses_sign else ""),
    )
    (out / "result.json").write_text(json.dumps(report, indent=2) + "\n")
    _plot(result.history, names, out)
    echo(
        f"{result.status}: loss {result.initial_loss:.6g} -> {result.best_loss:.6g} "
        f"(x{result.reduction:.3g} lower) in {report['iterations']} iterations; "
        f"tuned config {out / 'tuned.toml'}"
    )
    for k in rollout.weights:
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
