"""What a run records of an LQR baseline: the linearisation `(A, B)` of the model it is
designed on, its gain `K` and the eigenvalues of `A - B K`."""

import numpy as np

from ._closed_loop import ClosedLoop
from .controllers import LQR


def lqr_record(loop) -> dict | None:
    """`{"x_eq", "u_eq", "A", "B", "K", "closed_loop_eigenvalues"}` of the loop's `LQR`
    controller (None for another controller), as plain lists: `A = dF/dx`, `B = dF/du` of
    the loop's model at `(x_eq, u_eq)`, `K = R^-1 B' P` (`LQR.gain`), and the eigenvalues of
    `A - B K` as `{"real", "imag"}`, ordered by real part. They describe the linearised
    design model; where the plant differs from the model, its loop differs too."""
    if not isinstance(loop, ClosedLoop) or not isinstance(loop.controller, LQR):
        return None
    controller = loop.controller
    a, b = (np.asarray(m) for m in controller.linearisation(loop.model, loop.initial))
    gain = np.asarray(controller.gain(loop.model, loop.initial))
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
