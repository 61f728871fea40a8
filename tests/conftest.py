import os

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
    """The command line sets the process's directory of traced functions (`configure_jax`);
    a test that runs it in process does not leave it set for the tests after it."""
    from robust_adp.engine import _export_cache

    saved = list(_export_cache._DIRECTORY)
    yield
    _export_cache._DIRECTORY[:] = saved
