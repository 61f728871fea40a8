"""The Python examples of the docs run as written."""

import os
import re
from pathlib import Path

import numpy as np
import pytest

DOCS = Path(__file__).resolve().parent.parent / "docs"


def python_block_in(text: str, heading: str) -> str:
    """The first ```python block after `heading` in `text`."""
    start = text.index(heading)
    return re.search(r"```python\n(.*?)```", text[start:], re.S).group(1)


def python_block(page: str, heading: str) -> str:
    """The first ```python block after `heading` in `docs/<page>`."""
    return python_block_in((DOCS / page).read_text(), heading)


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


@pytest.mark.slow
@pytest.mark.ci
def test_the_readme_example_prints_what_the_readme_says(capsys):
    """The README's user plant under the thesis's loop (35 s): what it prints begins with the
    digits the README shows after `# `."""
    readme = (DOCS.parent / "README.md").read_text()
    code = python_block_in(readme, "## Your own system")
    shown = re.search(r"^# (True .*)$", code, re.M).group(1).split()
    cwd = os.getcwd()
    os.chdir(DOCS.parent)  # the example loads configs/ relative to the repository root
    try:
        exec(compile(code, "README", "exec"), {})
    finally:
        os.chdir(cwd)
    printed = capsys.readouterr().out.split()
    assert len(printed) == len(shown) == 3
    for value, expected in zip(printed, shown, strict=True):
        assert value.startswith(expected.rstrip(".")), (value, expected)
