"""What every output records about the software that produced it; `python -m robust_adp`."""

import importlib.metadata
import platform
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from robust_adp._provenance import provenance, provenance_attrs

ROOT = Path(__file__).resolve().parent.parent


def test_provenance_names_the_packages_and_the_device():
    record = provenance()
    assert set(record["versions"]) == {
        "python",
        "robust-adp",
        "jax",
        "jaxlib",
        "diffrax",
        "equinox",
        "optax",
        "numpy",
    }
    assert record["versions"]["jax"] == jax.__version__
    assert record["versions"]["python"] == ".".join(map(str, sys.version_info[:3]))
    assert record["device"]["platform"] == jax.devices()[0].platform
    assert "seeds" not in record  # not stated where the caller does not know them
    assert provenance({})["seeds"] == {}
    assert provenance({"monte_carlo.seed": 3})["seeds"] == {"monte_carlo.seed": 3}


PACKAGES = ("robust-adp", "jax", "jaxlib", "diffrax", "equinox", "optax", "numpy")


def test_provenance_attrs_are_flat_strings_with_the_installed_versions():
    attrs = provenance_attrs({"scenarios.monte_carlo.seed": 7})
    assert all(isinstance(k, str) and isinstance(v, str) for k, v in attrs.items())
    assert all(k.startswith("provenance_") for k in attrs)
    for package in PACKAGES:
        name = package.replace("-", "_")
        assert attrs[f"provenance_{name}_version"] == importlib.metadata.version(package)
    assert attrs["provenance_python_version"] == platform.python_version()
    assert attrs["provenance_device_kind"] == jax.devices()[0].device_kind
    assert attrs["provenance_device_platform"] == jax.devices()[0].platform
    assert attrs["provenance_seed_scenarios_monte_carlo_seed"] == "7"
    assert not any(k.startswith("provenance_seed_") for k in provenance_attrs())


@pytest.mark.skipif(not (ROOT / ".git").exists(), reason="not run from a git checkout")
def test_provenance_records_the_checkout_commit():
    head = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    assert provenance()["git_commit"].removesuffix("+dirty") == head
    assert provenance_attrs()["provenance_git_commit"].removesuffix("+dirty") == head


def test_python_dash_m_runs_the_command_line():
    proc = subprocess.run(
        [sys.executable, "-m", "robust_adp", "--version"], capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("robust-adp, version ")
