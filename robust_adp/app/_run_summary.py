"""What `robust-adp run` prints of a finished run: the result line (every scalar with its
unit), the LQR baseline's linear quantities, and notes on what the numbers need to be read
right (mixed-unit sums, a solver that rejects most of its steps)."""

import dataclasses

import numpy as np

from .. import ClosedLoop
from ._metric_units import mixed_notes, with_unit

# A run whose solver rejects more than this share of its steps chatters on a discontinuity.
REJECTED_SHARE = 0.5


def result_line(metrics: dict) -> str:
    """`status ok  RMSE 0.1405 [rad]  E_T 3.39e+05 [N m]  CE critic 1.2 [-]  ...`."""
    units = metrics.get("units", {})
    line = (
        f"status {metrics['status']}  RMSE {with_unit(metrics['rmse'], '.5g', units.get('rmse'))}"
        f"  E_T {with_unit(metrics['energy'], '.5g', units.get('energy'))}"
    )
    if "critic_weight_error" in metrics:
        critic = with_unit(metrics["critic_weight_error"], ".4g", units.get("critic_weight_error"))
        actor = with_unit(metrics["actor_weight_error"], ".4g", units.get("actor_weight_error"))
        line += f"  CE critic {critic}  CE actor {actor}"
    if "observer_convergence_time" in metrics:
        time = metrics["observer_convergence_time"]
        line += f"  NDO conv. {with_unit(time, '.4g', units.get('observer_convergence_time'))}"
    return line


def _matrix(name: str, values) -> list[str]:
    text = np.array2string(
        np.asarray(values, dtype=float), precision=5, suppress_small=True, max_line_width=96
    )
    lines = text.splitlines()
    pad = " " * (len(name) + 3)
    return [f"  {name} = {lines[0]}", *(f"  {pad}{line}" for line in lines[1:])]


def lqr_lines(record: dict) -> list[str]:
    """The LQR baseline's quantities of `metrics.json` (`_lqr_record.lqr_record`): the gain,
    the closed-loop eigenvalues and the linearisation."""
    eigenvalues = record["closed_loop_eigenvalues"]
    values = [
        complex(re, im) for re, im in zip(eigenvalues["real"], eigenvalues["imag"], strict=True)
    ]
    written = ", ".join(f"{v.real:.5g}" if v.imag == 0 else f"{v:.5g}" for v in values)
    return [
        f"LQR of the model linearised at x_eq = {record['x_eq']}, u_eq = {record['u_eq']}:",
        *_matrix("K", record["K"]),
        f"  eigenvalues of A - B K: {written}",
        *_matrix("A", record["A"]),
        *_matrix("B", record["B"]),
    ]


def rejected_note(metrics: dict, loop) -> str | None:
    """A hint where the solver rejected more than half its steps: the adaptive step chatters
    on a discontinuity, most often the exact `sgn` of a robust term (`sign_width = 0`)."""
    steps, rejected = metrics.get("num_steps", 0), metrics.get("num_rejected_steps", 0)
    if not steps or rejected <= REJECTED_SHARE * steps:
        return None
    controller = loop.controller if isinstance(loop, ClosedLoop) else None
    fields = () if controller is None else {f.name for f in dataclasses.fields(controller)}
    if "sign_width" in fields and float(np.max(np.asarray(controller.sign_width))) == 0:
        cause = "the exact sgn of the controller (sign_width = 0)"
        fix = "set controller.sign_width > 0 (a smoothed sgn, tanh(s / width)), or "
    else:
        cause = "a discontinuity in the loop"
        fix = ""
    return (
        f"{round(100 * rejected / steps)} % of the solver's {steps} steps were rejected: the "
        f"step size chatters on {cause}; {fix}take fixed steps (sim.adaptive = false with a "
        "small sim.dt)"
    )


def notes(metrics: dict, loop) -> list[str]:
    """The notes printed under the result line: mixed units, rejected steps."""
    out = mixed_notes(metrics)
    rejected = rejected_note(metrics, loop)
    return out + ([rejected] if rejected else [])
