"""What every output records about the software that produced it; `python -m robust_adp`."""

import importlib.metadata
import json
import platform
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from robust_adp.app._provenance import provenance, provenance_attrs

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


PROVENANCE_KEYS = {"versions", "device", "machine", "git_commit", "seeds"}


def _short_configs(directory: Path, names, **sim) -> list[Path]:
    """Configs extending the shipped ones, with the `[sim]` keys `sim`."""
    directory.mkdir(exist_ok=True)
    paths = []
    for name in names:
        path = directory / f"{name}.toml"
        settings = "".join(f"{key} = {value!r}\n" for key, value in sim.items())
        path.write_text(
            f'extends = "{(ROOT / "configs" / name).as_posix()}.toml"\n[sim]\n{settings}'
        )
        paths.append(path)
    return paths


def _check_record(record: dict) -> None:
    assert set(record) == PROVENANCE_KEYS
    assert record["seeds"] == {}  # the runs draw nothing at random
    for package in PACKAGES:
        assert record["versions"][package] == importlib.metadata.version(package)


def test_compare_records_the_provenance_beside_its_table(tmp_path):
    from robust_adp.app._compare import compare

    configs = _short_configs(tmp_path / "configs", ["arm_pd", "arm_computed_torque"], t1=0.05)
    out = tmp_path / "compare"
    compare(configs, out, figures=False, echo=lambda message: None)
    _check_record(json.loads((out / "provenance.json").read_text()))
    rows = json.loads((out / "table.json").read_text())  # still one row per config
    assert [row["run"] for row in rows] == ["arm_pd", "arm_computed_torque"]
    # A second compare replaces the directory it wrote.
    compare(configs, out, figures=False, echo=lambda message: None)


@pytest.mark.slow
@pytest.mark.ci
def test_reproduce_records_the_provenance_beside_its_table_and_in_its_figure(tmp_path):
    """The six studies shortened (the arm's to 0.05 s; the vessel's to the 20 s its RMSE-at-T
    rows need, at a loose tolerance; about a minute)."""
    from PIL import Image

    from robust_adp.app._reproduce import reproduce

    configs = tmp_path / "configs"
    arm = ["arm_rise", "arm_tv_rise", "arm_rise_printed", "arm_tv_rise_printed"]
    _short_configs(configs, arm, t1=0.05)
    vessel = dict(t1=20.0, rtol=1e-4, atol=1e-4, sample_dt=0.02, output_dt=1.0)
    _short_configs(configs, ["vessel_no_ndo", "vessel_ndo"], **vessel)
    out = tmp_path / "reproduce"
    reproduce(configs, out, quiet=True, echo=lambda message: None)
    record = json.loads((out / "provenance.json").read_text())
    _check_record(record)
    rows = json.loads((out / "table.json").read_text())
    assert {row["study"] for row in rows} == {"ch3_arm", "ch4_vessel"}
    with Image.open(out / "rmse_vs_length.png") as image:
        assert json.loads(image.text["provenance"]) == record
