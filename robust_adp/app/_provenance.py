"""What produced an output: the versions of the software that computed it, the device, the
checkout's commit and the seeds of the random draws."""

import importlib.metadata
import platform
import re
import subprocess
from collections.abc import Mapping
from pathlib import Path

import jax

_PACKAGES = ("robust-adp", "jax", "jaxlib", "diffrax", "equinox", "optax", "numpy")
_SOURCE = Path(__file__).resolve().parents[2]

PROVENANCE_PREFIX = "provenance_"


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


def provenance(seeds: Mapping[str, int] | None = None) -> dict:
    """The versions of robust-adp, Python and the numerical packages, the device kind, the
    git commit when run from a checkout, and, where given, `seeds` (the seed of each random
    draw of the output, by where it is set: `{"scenarios.monte_carlo.seed": 7}`; `{}` for
    an output that draws nothing): recorded in every output the command line writes."""
    device = jax.devices()[0]
    record = {
        "versions": {"python": platform.python_version()}
        | {package: _version(package) for package in _PACKAGES},
        "device": {"platform": device.platform, "kind": device.device_kind},
        "machine": platform.machine(),
        "git_commit": _git_commit(),
    }
    if seeds is not None:
        record["seeds"] = {key: int(seed) for key, seed in seeds.items()}
    return record


def _attribute_name(key: str) -> str:
    return re.sub(r"[^0-9A-Za-z]+", "_", key).strip("_").lower()


def provenance_attrs(seeds: Mapping[str, int] | None = None) -> dict[str, str]:
    """`provenance(seeds)` as flat string attributes for a netCDF or zarr file, every name
    starting with `provenance_`:

    - `provenance_<package>_version` for `python`, `robust_adp`, `jax`, `jaxlib`,
      `diffrax`, `equinox`, `optax`, `numpy` (`"not installed"` for a missing package);
    - `provenance_device_platform`, `provenance_device_kind`, `provenance_machine`;
    - `provenance_git_commit`, only when run from a git checkout;
    - `provenance_seed_<where>` for each seed, `<where>` its key with every run of
      characters other than letters and digits made one `_` (`scenarios.monte_carlo.seed`:
      `provenance_seed_scenarios_monte_carlo_seed`)."""
    record = provenance(seeds)
    attrs = {
        f"{PROVENANCE_PREFIX}{_attribute_name(package)}_version": version or "not installed"
        for package, version in record["versions"].items()
    }
    attrs[f"{PROVENANCE_PREFIX}device_platform"] = record["device"]["platform"]
    attrs[f"{PROVENANCE_PREFIX}device_kind"] = record["device"]["kind"]
    attrs[f"{PROVENANCE_PREFIX}machine"] = record["machine"]
    if record["git_commit"] is not None:
        attrs[f"{PROVENANCE_PREFIX}git_commit"] = record["git_commit"]
    for key, seed in record.get("seeds", {}).items():
        attrs[f"{PROVENANCE_PREFIX}seed_{_attribute_name(key)}"] = str(seed)
    return attrs
