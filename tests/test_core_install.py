"""The library stands without the application: `import robust_adp` pulls in none of the
application's packages, no module of the library imports one (or `robust_adp.app`), the
library's dependencies in pyproject.toml are the ones its modules import, and the tests CI runs
in an environment of only those dependencies import nothing of the application.

CI installs `[tool.robust-adp] core-dependencies` alone into a fresh environment and runs
`core-tests` there (`.ci/run`), which proves the same on a real install."""

import ast
import json
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

import robust_adp as radp

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "robust_adp"
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())
CORE_DEPENDENCIES = PYPROJECT["tool"]["robust-adp"]["core-dependencies"]
CORE_TESTS = PYPROJECT["tool"]["robust-adp"]["core-tests"]

# The import names of the library's dependencies (distribution names in pyproject.toml).
CORE_IMPORTS = {
    "jax": {"jax", "jaxlib"},
    "ml_dtypes": {"ml_dtypes"},
    "flatbuffers": {"flatbuffers"},
    "diffrax": {"diffrax"},
    "equinox": {"equinox"},
    "optax": {"optax"},
    "optimistix": {"optimistix"},
    "jaxtyping": {"jaxtyping"},
    "numpy": {"numpy"},
}
# Packages only the application (or, scipy, the tests) uses: `import robust_adp` imports none.
APPLICATION = (
    "matplotlib",
    "pydantic",
    "click",
    "tomli_w",
    "xarray",
    "h5netcdf",
    "h5py",
    "tqdm",
    "dask",
    "distributed",
    "zarr",
    "pandas",
    "scipy",
)


def _name(requirement: str) -> str:
    return requirement.split(">")[0].split("<")[0].split("=")[0].split("[")[0].strip()


def _library_files() -> list[Path]:
    """The library's modules: all but the application's and `__main__.py` (`python -m
    robust_adp` runs the command line, and `import robust_adp` never imports it)."""
    return sorted(
        p
        for p in PACKAGE.rglob("*.py")
        if "app" not in p.relative_to(PACKAGE).parts and p.name != "__main__.py"
    )


def _imports(path: Path) -> set[tuple[int, str]]:
    """Every module `path` imports, at any depth (imports inside functions too): absolute
    names, and relative ones as (level, module)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {(0, alias.name) for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            found.add((node.level, node.module or ""))
            if node.module is None:  # from . import a, b: the names are modules
                found |= {(node.level, alias.name) for alias in node.names}
    return found


def _resolved(path: Path, level: int, module: str) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    base = parts[: len(parts) - level]
    return ".".join([*base, *([module] if module else [])])


def test_import_robust_adp_pulls_in_no_application_package():
    code = "import sys, json; import robust_adp; print(json.dumps(sorted(m for m in sys.modules)))"
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT
    )
    modules = json.loads(done.stdout)
    tops = {m.split(".")[0] for m in modules}
    assert not tops & set(APPLICATION), sorted(tops & set(APPLICATION))
    assert not [m for m in modules if m.startswith("robust_adp.app")]
    # The library's namespaces are all there.
    for name in ("robust_adp.engine", "robust_adp.sweep", "robust_adp.tune", "robust_adp.plants"):
        assert name in modules


def test_no_library_module_imports_the_application_or_its_packages():
    allowed = set(sys.stdlib_module_names) | set().union(*CORE_IMPORTS.values()) | {"robust_adp"}
    problems = []
    for path in _library_files():
        for level, module in _imports(path):
            name = _resolved(path, level, module) if level else module
            if name.startswith("robust_adp.app") or name.split(".")[0] not in allowed:
                problems.append(f"{path.relative_to(ROOT)}: {name}")
    assert not problems, problems


def _private(dotted: str) -> bool:
    return any(part.startswith("_") for part in dotted.split("."))


def test_the_application_uses_only_public_names_of_the_library():
    """No module of `robust_adp.app` imports a private module or name of the library
    (`robust_adp._axes`, `robust_adp.engine._simulate`, `from robust_adp import _x`); it uses
    what the library's packages export, as a user's application would."""
    problems = []
    for path in sorted((PACKAGE / "app").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                module = (
                    _resolved(path, node.level, node.module or "")
                    if node.level
                    else node.module or ""
                )
                targets = [module] + [f"{module}.{alias.name}" for alias in node.names]
            elif isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            else:
                continue
            for target in targets:
                if target.startswith("robust_adp.") and not target.startswith("robust_adp.app"):
                    if _private(target.removeprefix("robust_adp.")):
                        problems.append(f"{path.relative_to(ROOT)}: {target}")
    assert not problems, problems


def test_the_core_dependencies_are_dependencies_and_what_the_library_imports():
    dependencies = {_name(r): r for r in PYPROJECT["project"]["dependencies"]}
    for requirement in CORE_DEPENDENCIES:
        assert dependencies.get(_name(requirement)) == requirement, requirement
    assert {_name(r) for r in CORE_DEPENDENCIES} == set(CORE_IMPORTS)
    imported = {
        module.split(".")[0]
        for path in _library_files()
        for level, module in _imports(path)
        if not level
    }
    for distribution, names in CORE_IMPORTS.items():
        if distribution in ("ml_dtypes", "flatbuffers"):
            continue  # needed at run time by JAX and equinox, with bounds of their own here
        assert names & imported, f"{distribution} is a core dependency nothing imports"


def test_the_core_tests_import_nothing_of_the_application():
    tests = ROOT / "tests"
    assert "tests/test_core_install.py" in CORE_TESTS
    problems = []
    for entry in CORE_TESTS:
        path = ROOT / entry
        assert path.is_file(), entry
        helpers = {p.stem for p in tests.glob("_*.py")} | {"conftest", "scipy_reference"}
        files = [path, tests / "conftest.py"]
        files += [tests / f"{m}.py" for _, m in _imports(path) if m in helpers]
        for file in files:
            for _, module in _imports(file):
                top = module.split(".")[0]
                if module.startswith("robust_adp.app") or (top in APPLICATION and top != "scipy"):
                    problems.append(f"{file.relative_to(ROOT)}: {module}")
    assert not problems, problems


def _example():
    """examples/regulator.py, the control-affine regulator built in Python."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "_regulator_example", ROOT / "examples" / "regulator.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


EXAMPLE = _example()


def _regulator(kc: float):
    """The example's learned regulator (without its probing), critic gain `kc`."""
    return radp.regulator(EXAMPLE.drift, EXAMPLE.input_matrix, EXAMPLE.learner(kc), [1.0, 1.0])


SIM = dict(t1=0.5, rtol=1e-9, atol=1e-9, sample_dt=0.01, output_dt=0.05)


@pytest.fixture(scope="module")
def small_sweep():
    axes = [radp.Grid("learner.kc", [2.0, -1.0, 10.0], name="kc")]
    sim = radp.SimulationSettings(**SIM)
    return radp.sweep(_regulator(1.0), axes, sim=sim, stepping="independent", chunk_size=2)


def test_a_sweep_returns_its_outputs_as_arrays_one_row_per_variant(small_sweep):
    results = small_sweep
    assert isinstance(results, radp.SweepResults)
    assert results.block is None and results.plan.grid.num_blocks == 2
    np.testing.assert_array_equal(results.plan.grid.values[:, 0], [2.0, -1.0, 10.0])
    assert list(results.status) == ["ok", "invalid", "ok"]
    assert "kc" in results.invalid_reason[1]
    assert results.invalid_reason[0] == results.invalid_reason[2] == ""
    rmse = np.asarray(results.outputs["rmse"])
    weights = np.asarray(results.outputs["final_critic_weights"])
    assert rmse.shape == (3,) and weights.shape == (3, 3)
    # Each valid variant is the loop run alone with its value.
    for row, kc in ((0, 2.0), (2, 10.0)):
        traj = radp.simulate(_regulator(kc), SIM["t1"], **_options())
        alone = radp.metrics.trajectory_metrics(traj)
        np.testing.assert_allclose(rmse[row], alone["rmse"], rtol=1e-9)
        np.testing.assert_allclose(weights[row], traj.final_state.learner.critic_weights, rtol=1e-9)
    assert not np.allclose(weights[0], weights[2])


def _options() -> dict:
    return radp.SimulationSettings(**SIM).simulate_options()
