"""A gradient search for all six numbers of Table 3.1 at once: the sum of the two tuning
objectives of `configs/tuning/table31_rise.toml` and `table31_tv_rise.toml` (each the squared
relative distance to its column's RMSE, E_T and CE), minimised with `robust_adp.tune.minimise`
over the parameters the two specs share, from several starting points; the first gradient is
checked against central differences of the loss.

    python tools/table31_search.py --out runs/search                 # the specs' own start
    python tools/table31_search.py --out runs/search --start phi0=1000,phi1=0.01 --start ...
    python tools/table31_search.py --out runs/search --set controller.subtract_initial=false
    python tools/table31_search.py --out runs/search --no-spec-start --start phi0=1000 --check v

Writes `OUT/search.json` (each start's history, its end and the six numbers there, the
gradient check, `--check` naming the parameters it covers) after every iteration, so that an
interrupted search keeps what it found. With `ROBUST_ADP_CACHE` set, the compiled gradient is
kept there (`robust_adp.app.use_cache`).
"""

import argparse
import dataclasses
import json
import math
import os
import time
from pathlib import Path

import equinox as eqx
import jax
import numpy as np

import robust_adp.app

if os.environ.get("ROBUST_ADP_CACHE"):
    robust_adp.app.use_cache()  # the gradient compiles once for every start (and later processes)
else:
    jax.config.update("jax_enable_x64", True)

from robust_adp.app._atomic import write_text  # noqa: E402
from robust_adp.app._provenance import provenance  # noqa: E402
from robust_adp.app.tune import read_tune_spec  # noqa: E402
from robust_adp.tune import make_optimizer, minimise  # noqa: E402
from robust_adp.tune._tune import ForwardTerms, Rollout, RolloutLoss  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SPECS = {c: ROOT / "configs" / "tuning" / f"table31_{c}.toml" for c in ("rise", "tv_rise")}


class JointLoss(eqx.Module):
    """The sum of the columns' losses at the same parameter values."""

    losses: tuple

    def __call__(self, values, adjoint):
        return sum(loss(values, adjoint) for loss in self.losses)


def build(overrides):
    """The two specs read with `overrides`, their rollouts, losses and forward terms."""
    columns = {}
    for column, path in SPECS.items():
        spec, study = read_tune_spec(path, overrides)
        rollout = Rollout(study.loop, spec.parameters(), study.sim, None, spec.gradient)
        objective = spec.objective.objective()
        columns[column] = dict(
            spec=spec,
            study=study,
            rollout=rollout,
            objective=objective,
            loss=RolloutLoss(rollout, objective, study.metrics, "mean"),
        )
    names = [[p.label for p in c["rollout"].parameters] for c in columns.values()]
    if names[0] != names[1]:
        raise SystemExit(f"the specs tune different parameters: {names[0]} and {names[1]}")
    return columns


def terms(columns, values) -> dict:
    """Each column's RMSE, E_T and CE (critic) at `values`, and its objective."""
    out = {}
    for column, c in columns.items():
        forward = c.setdefault(
            "forward", ForwardTerms(c["rollout"], c["objective"], c["study"].metrics)
        )
        found = forward(values)
        found.pop("num_steps")
        numbers = {k: float(np.mean(v)) for k, v in found.items()}
        numbers["objective"] = float(c["objective"].of_terms(numbers))
        out[column] = numbers
    return out


def gradient_check(columns, parameters, values, gradient, step=1e-3, names=None):
    """The search's first gradient (`gradient`, by name: d loss / d log(value) for a log
    parameter, d loss / d value otherwise) against central differences of the loss at
    `value * exp(+-step)` (log) or `value +- h`, `h = step * max(1, |value|)`; only the
    parameters `names` if given."""
    check = {}
    for p in parameters:
        if names and p.label not in names:
            continue
        h = step if p.log else step * max(1.0, abs(values[p.label]))
        shifted = []
        for sign in (1.0, -1.0):
            moved = dict(values)
            moved[p.label] = (
                values[p.label] * math.exp(sign * h) if p.log else values[p.label] + sign * h
            )
            shifted.append(sum(t["objective"] for t in terms(columns, moved).values()))
        difference = (shifted[0] - shifted[1]) / (2 * h)
        check[p.label] = {"autodiff": gradient[p.label], "central_difference": difference}
    return {"step": step, "gradient": check}


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument("--start", action="append", default=[], help="name=value,... (repeat)")
    parser.add_argument("--iterations", type=int)
    parser.add_argument("--no-spec-start", action="store_true", help="only the --start points")
    parser.add_argument("--no-check", action="store_true")
    parser.add_argument("--check", action="append", default=[], help="check only NAME (repeat)")
    parser.add_argument("--check-step", type=float, default=1e-3, help="relative step (1e-3)")
    args = parser.parse_args(argv)
    columns = build(args.overrides)
    first = next(iter(columns.values()))
    spec, parameters = first["spec"], list(first["rollout"].parameters)
    base = {p.label: p.initial for p in parameters}
    starts = [] if args.no_spec_start else [base]
    starts += [
        base | {k: float(v) for k, v in (item.split("=") for item in text.split(","))}
        for text in args.start
    ]
    if not starts:
        parser.error("--no-spec-start needs a --start")
    unknown = {k for values in starts for k in values} - set(base) | set(args.check) - set(base)
    if unknown:
        parser.error(f"--start/--check: no parameter named {sorted(unknown)}; tuned: {list(base)}")
    optimizer = make_optimizer(spec.optimizer.name, spec.optimizer.settings())
    joint = JointLoss(tuple(c["loss"] for c in columns.values()))
    args.out.mkdir(parents=True, exist_ok=True)
    record = {
        "specs": {k: str(v.relative_to(ROOT)) for k, v in SPECS.items()},
        "overrides": args.overrides,
        "provenance": provenance(seeds={}),
        "starts": [],
    }

    def write():
        write_text(args.out / "search.json", json.dumps(record, indent=2) + "\n")

    for values in starts:
        began = time.perf_counter()
        start = [dataclasses.replace(p, initial=values[p.label]) for p in parameters]
        partial = {"start": values, "status": "running", "history": []}
        record["starts"].append(partial)

        def progress(it, partial=partial):
            print(
                f"  it {it.iteration:2d} loss {it.loss:.5g} "
                + " ".join(f"{k}={v:.4g}" for k, v in it.values.items()),
                flush=True,
            )
            partial["history"].append(dataclasses.asdict(it))
            write()

        result = minimise(
            joint,
            start,
            optimizer=optimizer,
            iterations=args.iterations or spec.iterations,
            gradient=spec.gradient,
            rtol=spec.rtol,
            callback=progress,
        )
        record["starts"][-1] = {
            "start": values,
            "status": result.status,
            "best": result.best,
            "best_loss": result.best_loss,
            "history": [dataclasses.asdict(h) for h in result.history],
            "numbers_at_start": terms(columns, values),
            "numbers_at_best": terms(columns, result.best),
            "seconds": time.perf_counter() - began,
        }
        write()
        print(json.dumps(record["starts"][-1]["numbers_at_best"]), flush=True)
        if not args.no_check and "gradient_check" not in record:
            record["gradient_check"] = gradient_check(
                columns,
                parameters,
                values,
                result.history[0].gradient,
                step=args.check_step,
                names=args.check,
            )
            print("gradient check:", json.dumps(record["gradient_check"]), flush=True)
        write()


if __name__ == "__main__":
    main()
