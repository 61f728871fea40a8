"""What produced an output: the versions of the software that computed it and the device."""

import importlib.metadata
import platform
import subprocess
from pathlib import Path

import jax

_PACKAGES = ("robust-adp", "jax", "jaxlib", "diffrax", "equinox", "optax", "numpy")
_SOURCE = Path(__file__).resolve().parent.parent


def _version(package: str) -> str | None:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


def _git_commit() -> str | None:
    """The commit of the checkout the package runs from (with `+dirty` for uncommitted
    changes), None for an installed copy."""
    if not (_SOURCE / ".git").exists():
        return None

    def run(*args):
        return subprocess.run(
            ["git", "-C", str(_SOURCE), *args], capture_output=True, text=True, timeout=10
        )

    try:
        commit = run("rev-parse", "HEAD")
        if commit.returncode != 0:
            return None
        dirty = run("status", "--porcelain", "--untracked-files=no").stdout.strip()
        return commit.stdout.strip() + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return None


def provenance() -> dict:
    """The versions of robust-adp, Python and the numerical packages, the device kind, and the
    git commit when run from a checkout: recorded in every output the command line writes."""
    device = jax.devices()[0]
    return {
        "versions": {"python": platform.python_version()}
        | {package: _version(package) for package in _PACKAGES},
        "device": {"platform": device.platform, "kind": device.device_kind},
        "machine": platform.machine(),
        "git_commit": _git_commit(),
    }
