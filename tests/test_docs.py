"""The Python examples of the docs run as written."""

import re
from pathlib import Path

import numpy as np

DOCS = Path(__file__).resolve().parent.parent / "docs"


def python_block(page: str, heading: str) -> str:
    """The first ```python block after `heading` in `docs/<page>`."""
    text = (DOCS / page).read_text()
    start = text.index(heading)
    return re.search(r"```python\n(.*?)```", text[start:], re.S).group(1)


def test_the_whole_loop_in_python_runs_and_tracks(capsys):
    """own-system.md's pendulum under RISE and the actor-critic: it runs, and the tracking
    error at the end is a fraction of the initial 0.3 rad."""
    namespace = {}
    exec(
        compile(python_block("own-system.md", "## A whole loop in Python"), "docs", "exec"),
        namespace,
    )
    traj = namespace["traj"]
    assert bool(traj.ok)
    error = np.abs(np.asarray(traj.tracking_error)[:, 0])
    assert error[0] > 0.25
    assert error[-100:].max() < 0.1 * error[0]
    assert capsys.readouterr().out.startswith("True ")
