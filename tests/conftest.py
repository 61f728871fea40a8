import os
import sys

# Two host devices for the sharding tests; must be set before JAX initialises.
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import pathlib  # noqa: E402

import pytest  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"


@pytest.fixture(scope="session")
def configs_dir():
    return CONFIGS


@pytest.fixture(autouse=True)
def _engine_cache_directory_restored():
    """The command line sets the process's directory of traced functions and routes the
    engine's compiled calls through it (`robust_adp.app.configure`); a test that runs it in
    process does not leave either set for the tests after it. (The core tests run without the
    application's packages: it is restored only where it was imported.)"""
    from robust_adp.engine import _compiled

    saved = list(_compiled._COMPILER)
    cache = sys.modules.get("robust_adp.app._export_cache")
    directory = None if cache is None else list(cache._DIRECTORY)
    yield
    _compiled._COMPILER[:] = saved
    cache = sys.modules.get("robust_adp.app._export_cache")
    if cache is not None:
        cache._DIRECTORY[:] = [None] if directory is None else directory
