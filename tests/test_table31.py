"""The shipped Table 3.1 maps (`sweeps/table31_*.toml`): each spec runs as the command line
runs it, on a grid cut to the first and last value of every axis (and zip group) at a short
horizon, and one variant's metrics are those of a single run of the same config with its
values set (`--set`), which checks that every axis reaches the leaf its comments describe."""

import tomllib
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from robust_adp.app._run import run_config
from robust_adp.app.config import load_config
from robust_adp.app.sweep import run_sweep
from robust_adp.app.sweep._spec import expand, read_spec

from .conftest import ROOT

SPECS = sorted((ROOT / "sweeps").glob("table31_*.toml"))
T1 = 0.1
THESIS = {"RMSE 0.2073 / 0.2072", "E_T 2.4767e6 / 2.4637e6", "CE 0.0771 / 0.0450"}


def _cut(spec: dict) -> dict:
    """The spec with each axis cut to its first and last value (a zip group alike), and the
    bases' paths absolute (the copy is written elsewhere)."""
    cut = dict(spec)
    axes = []
    spaces = {"values": lambda *v: list(v), "linspace": np.linspace, "logspace": np.logspace}
    for axis in spec.get("axis", []):
        (kind,) = set(axis) & set(spaces)
        values = np.ravel(spaces[kind](*axis[kind]) if kind != "values" else axis[kind])
        rest = {k: v for k, v in axis.items() if k != kind}
        axes.append(rest | {"values": [float(values[0]), float(values[-1])]})
    cut["axis"] = axes
    if "monte_carlo" in spec:
        cut["monte_carlo"] = dict(spec["monte_carlo"], samples=2)
    # One base: the axes reach both (`test_every_map_...`), and each base is one more compile.
    cut["base"] = {"tv_rise": str((ROOT / "sweeps" / spec["base"]["tv_rise"]).resolve())}
    return cut


@pytest.mark.slow
@pytest.mark.ci
def test_every_map_names_both_columns_of_the_table_and_the_thesis_values():
    """Both controllers, the thesis's numbers in the comments, and every axis resolved on
    both loops (as `robust-adp sweep` resolves them before it compiles)."""
    assert len(SPECS) >= 10
    for path in SPECS:
        spec = tomllib.loads(path.read_text())
        assert set(spec["base"]) == {"rise", "tv_rise"}, path.name
        assert spec["name"] == path.stem
        text = path.read_text()
        assert all(value in text for value in THESIS), path.name
        parsed, studies = read_spec(path)
        tables = expand(parsed, studies)
        assert set(tables) == {"rise", "tv_rise"}, path.name
        assert tables["rise"].shape == tables["tv_rise"].shape, path.name


_MAPS = [pytest.param(p, id=p.stem) for p in SPECS]


@pytest.mark.slow
@pytest.mark.ci
@pytest.mark.parametrize("path", _MAPS)
def test_a_map_runs_and_its_last_variant_is_a_single_run(path, tmp_path):
    spec = tomllib.loads(path.read_text())
    cut = tmp_path / path.name
    cut.write_text(tomli_w.dumps(_cut(spec)))
    overrides = [f"sim.t1={T1}"]
    results = run_sweep(cut, tmp_path / "out", overrides=overrides, echo=lambda *a: None)
    assert set(results["status"].values.ravel()) == {"ok"}, path.name
    # The last variant: every axis at its last value.
    variant = {d: -1 for d in results["status"].dims if d != "base"}
    chosen = results.sel(base="tv_rise") if "base" in results.dims else results
    chosen = chosen.isel(variant)
    sets = [f"{axis['path']}={axis['values'][-1]!r}" for axis in _cut(spec)["axis"]]
    # A Monte Carlo's drawn values, from the variant's coordinates (each names its leaf).
    prefix = "swept value of "
    for name, coordinate in chosen.coords.items():
        label = coordinate.attrs.get("long_name", "")
        if label.startswith(prefix) and "sample" in results[name].dims:
            sets.append(f"{label.removeprefix(prefix)}={float(coordinate)!r}")
    if "monte_carlo" in spec:
        assert len(sets) == len(spec["monte_carlo"]["param"]) + len(spec.get("axis", []))
    config = load_config(
        ROOT / "sweeps" / spec["base"]["tv_rise"], [*spec.get("set", []), *overrides, *sets]
    )
    single = run_config(config).metrics
    # Variants of a lockstep batch share their steps (docs/sweeps.md): the learned weights
    # differ from a run on its own steps at the level the solver tolerance (1e-7) allows, the
    # RMSE and energy by far less.
    independent = spec.get("chunk_size") == 2
    for key, rtol in [
        ("rmse", 1e-6),
        ("energy", 1e-6),
        ("critic_weight_error", 1e-4),
        ("actor_weight_error", 1e-4),
    ]:
        ours = float(chosen[key])
        assert ours == pytest.approx(single[key], rel=1e-9 if independent else rtol), key
    assert Path(cut).exists()
