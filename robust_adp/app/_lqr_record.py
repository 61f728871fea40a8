"""What a run records of an LQR baseline: the linearisation `(A, B)` of the model it is
designed on, its gain `K` and the eigenvalues of `A - B K`."""

from pathlib import Path

import numpy as np

from .. import ClosedLoop
from ..controllers import LQR
from ._export_cache import prepare


def _design(controller: LQR, model, initial):
    a, b = controller.linearisation(model, initial)
    return a, b, controller.gain(model, initial)


def lqr_record(loop, directory: Path | None = None) -> dict | None:
    """`{"x_eq", "u_eq", "A", "B", "K", "closed_loop_eigenvalues"}` of the loop's `LQR`
    controller (None for another controller), as plain lists: `A = dF/dx`, `B = dF/du` of
    the loop's model at `(x_eq, u_eq)`, `K = R^-1 B' P` (`LQR.gain`), and the eigenvalues of
    `A - B K` as `{"real", "imag"}`, ordered by real part. They describe the linearised
    design model; where the plant differs from the model, its loop differs too.

    `(A, B, K)` are one compiled call (evaluated op by op, the Jacobians and the Riccati
    iteration of the two-link arm took seconds), kept in `directory` as the run's solve is
    (`_export_cache.prepare`; None: compiled in this process)."""
    if not isinstance(loop, ClosedLoop) or not isinstance(loop.controller, LQR):
        return None
    controller = loop.controller
    args = (controller, loop.model, loop.initial)
    design = prepare(_design, *args, directory=directory)
    a, b, gain = (np.asarray(m) for m in design(*args))
    eigenvalues = np.linalg.eigvals(a - b @ gain)
    eigenvalues = eigenvalues[np.lexsort((eigenvalues.imag, eigenvalues.real))]
    return {
        "x_eq": np.asarray(controller.x_eq).tolist(),
        "u_eq": np.asarray(controller.u_eq).tolist(),
        "A": a.tolist(),
        "B": b.tolist(),
        "K": gain.tolist(),
        "closed_loop_eigenvalues": {
            "real": eigenvalues.real.tolist(),
            "imag": eigenvalues.imag.tolist(),
        },
    }
