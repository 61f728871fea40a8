"""Components from the user's own code: `plugins = [...]` and `kind = "module:Class"`."""

import sys
import textwrap

import numpy as np
import pytest
from click.testing import CliRunner

from robust_adp import disturbances
from robust_adp.app.cli import main
from robust_adp.app.config import ConfigError, load_config
from robust_adp.app.config._plugins import PLUGIN_PREFIX

PLUGIN = textwrap.dedent(
    """
    import equinox as eqx
    import jax.numpy as jnp
    from jaxtyping import Array, Float

    from robust_adp.disturbances import DISTURBANCES, AbstractDisturbance


    class ConstantDisturbance(AbstractDisturbance):
        value: Float[Array, " n"] = eqx.field(converter=jnp.asarray)

        def __check_init__(self):
            if not jnp.all(jnp.isfinite(self.value)):
                raise ValueError("value: must be finite")

        def __call__(self, t, plant_state):
            return self.value


    DISTURBANCES["constant"] = ConstantDisturbance
    """
)


@pytest.fixture
def plugin_dir(tmp_path, configs_dir):
    """A folder with a plugin file and configs that use it; the registry and `sys.modules`
    are restored afterwards."""
    (tmp_path / "my_disturbances.py").write_text(PLUGIN)
    before = dict(disturbances.DISTURBANCES)
    yield tmp_path
    disturbances.DISTURBANCES.clear()
    disturbances.DISTURBANCES.update(before)
    sys.modules.pop(PLUGIN_PREFIX + "my_disturbances", None)  # the plugin file's module
    sys.modules.pop("my_disturbances", None)  # the same file imported by its import path


def _config(directory, configs_dir, body: str):
    path = directory / "study.toml"
    path.write_text(f'extends = "{configs_dir / "arm_rise.toml"}"\n' + textwrap.dedent(body))
    return path


def test_a_plugin_file_registers_a_kind(plugin_dir, configs_dir):
    path = _config(
        plugin_dir,
        configs_dir,
        """
        plugins = ["my_disturbances.py"]
        [disturbance]
        kind = "constant"
        value = [1.0, -2.0]
        """,
    )
    loop = load_config(path).loop
    assert type(loop.disturbance).__name__ == "ConstantDisturbance"
    np.testing.assert_array_equal(loop.disturbance(0.0, None), [1.0, -2.0])


def test_a_kind_names_a_class_by_import_path(plugin_dir, configs_dir, monkeypatch):
    monkeypatch.syspath_prepend(str(plugin_dir))
    path = _config(
        plugin_dir,
        configs_dir,
        """
        [disturbance]
        kind = "my_disturbances:ConstantDisturbance"
        value = [0.5, 0.5]
        """,
    )
    loop = load_config(path).loop
    np.testing.assert_array_equal(loop.disturbance(0.0, None), [0.5, 0.5])
    # The component's own checks apply, with the key path added.
    with pytest.raises(ConfigError, match=r"^disturbance\.value: must be finite$"):
        load_config(path, ["disturbance.value=[1.0, nan]"])


@pytest.mark.parametrize(
    "body, message",
    [
        ('plugins = ["no_such_module_here"]', r"^plugins\.0: cannot import 'no_such_module_here'"),
        ('plugins = ["missing.py"]', r"^plugins\.0: no such file .*missing\.py$"),
        (
            'plugins = ["broken.py"]',
            r"^plugins\.0: importing .*broken\.py raised ZeroDivisionError",
        ),
        ("plugins = 3", r"^plugins: must be a list"),
        ('[disturbance]\nkind = "no_such_module_here:X"', r"^disturbance\.kind: cannot import"),
        ('[disturbance]\nkind = "json:NoSuchClass"', r"^disturbance\.kind: module 'json' has no"),
        (
            '[disturbance]\nkind = "json:JSONDecoder"',
            r"^disturbance\.kind: json:JSONDecoder is not a subclass of AbstractDisturbance$",
        ),
        ('[disturbance]\nkind = "json:"', r"^disturbance\.kind: 'json:' is not of the form"),
        ("[disturbance]\nkind = [1]", r"^disturbance\.kind: must be a string"),
    ],
    ids=[
        "unimportable-module",
        "missing-file",
        "plugin-raises",
        "plugins-not-a-list",
        "kind-unimportable",
        "kind-no-such-class",
        "kind-wrong-family",
        "kind-malformed",
        "kind-not-a-string",
    ],
)
def test_bad_plugins_are_one_line(plugin_dir, configs_dir, body, message):
    (plugin_dir / "broken.py").write_text("1 / 0\n")
    path = _config(plugin_dir, configs_dir, body + "\n")
    with pytest.raises(ConfigError, match=message) as info:
        load_config(path)
    assert len(str(info.value).splitlines()) == 1


def test_a_bad_plugin_name_exits_2(plugin_dir, configs_dir):
    path = _config(plugin_dir, configs_dir, 'plugins = ["no_such_module_here"]\n')
    result = CliRunner().invoke(
        main, ["run", str(path), "--out", str(plugin_dir / "out")], env={"ROBUST_ADP_CACHE": ""}
    )
    assert result.exit_code == 2
    assert result.stderr.startswith("error: plugins.0: cannot import 'no_such_module_here'")
    assert len(result.stderr.splitlines()) == 1
    assert not (plugin_dir / "out").exists()
