"""The on-disk cache of traced functions (`robust_adp.app._export_cache`): a loaded function
gives the traced one's results bit for bit for any argument values, its key changes with
everything that changes the trace, and what it cannot describe or export is traced as usual.
Nothing read back runs code: a planted pickle is never loaded, a damaged entry is reported and
traced afresh, and a cache directory others could write is not used. The CLI's use of it,
across processes, is tested in test_cli."""

import os
import pickle

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from click.testing import CliRunner

import robust_adp as radp
import robust_adp.app
from robust_adp._axes import Grid
from robust_adp._custom_types import Array
from robust_adp.app import _export_cache as export_cache
from robust_adp.app import labelled
from robust_adp.app.cli import _setup_jax, main
from robust_adp.app.config import load_config
from robust_adp.tune import MetricObjective, TuneParameter, tune

from .conftest import CONFIGS


class Gain(eqx.Module):
    k: Array = eqx.field(converter=jnp.asarray)
    power: int = eqx.field(static=True)


def response(gain, x, scale):
    return {"y": gain.k * x**gain.power * scale, "total": jnp.sum(jnp.sin(x))}


def reference(gain, x, scale):
    return eqx.filter_jit(response)(gain, x, scale)


@pytest.fixture
def trusted(monkeypatch):
    """This module's function and class count as versioned code (by default only the
    package's own and its dependencies' do)."""
    monkeypatch.setattr(
        export_cache, "_TRUSTED_MODULES", export_cache._TRUSTED_MODULES + ("tests",)
    )
    fresh_process(monkeypatch)


def fresh_process(monkeypatch):
    """Forget what this process prepared, as a new process would."""
    monkeypatch.setattr(export_cache, "_PREPARED", {})
    monkeypatch.setattr(export_cache, "_EXPORTED", {})


def small_arguments():
    return Gain(jnp.ones(3), power=2), jnp.arange(3.0)


def assert_same(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        assert np.asarray(x).dtype == np.asarray(y).dtype


def test_loaded_function_reproduces_traced_one_for_new_values(trusted, monkeypatch, tmp_path):
    x = jnp.linspace(0.0, 1.0, 5)
    gain = Gain(jnp.array([1.5, -2.0, 0.5, 3.0, 1.0]), power=3)
    stored = export_cache.prepare(response, gain, x, 2.0, directory=tmp_path)
    assert stored.status == "stored"
    assert len(list(tmp_path.glob("*.jaxexport"))) == 1
    assert_same(stored(gain, x, 2.0), reference(gain, x, 2.0))

    fresh_process(monkeypatch)
    other_gain, other_x = Gain(-gain.k * 7.0, power=3), x + 0.25
    loaded = export_cache.prepare(response, other_gain, other_x, 2.0, directory=tmp_path)
    assert loaded.status == "hit"
    assert_same(loaded(other_gain, other_x, 2.0), reference(other_gain, other_x, 2.0))


def test_key_follows_what_changes_the_trace(trusted, monkeypatch):
    x = jnp.ones(4)
    gain = Gain(jnp.ones(4), power=2)
    key = export_cache.cache_key(response, (gain, x, 2.0))
    # Array values are traced, so they leave the key unchanged.
    assert export_cache.cache_key(response, (Gain(gain.k * 3, 2), -x, 2.0)) == key
    changed = [
        (Gain(gain.k, power=3), x, 2.0),  # a static field
        (gain, x, 2.5),  # a Python float (static under filter_jit)
        (gain, jnp.ones(5), 2.0),  # a shape
        (gain, jnp.ones(4, jnp.float32), 2.0),  # a dtype
        (Gain(jnp.asarray(1.0), 2), x, 2.0),  # weak (from a Python scalar) vs strong type
        (gain, np.ones(4), 2),  # int vs float static
    ]
    for args in changed:
        assert export_cache.cache_key(response, args) != key, args
    assert export_cache.cache_key(reference, (gain, x, 2.0)) != key

    monkeypatch.setattr(export_cache, "_source_digest", lambda: "edited source")
    assert export_cache.cache_key(response, (gain, x, 2.0)) != key
    monkeypatch.undo()
    monkeypatch.setattr(
        export_cache, "_TRUSTED_MODULES", export_cache._TRUSTED_MODULES + ("tests",)
    )
    import equinox._errors

    monkeypatch.setattr(equinox._errors, "EQX_ON_ERROR", "breakpoint")
    assert export_cache.cache_key(response, (gain, x, 2.0)) != key


def test_what_cannot_be_described_is_traced_as_usual(tmp_path, monkeypatch):
    fresh_process(monkeypatch)
    gain, x = small_arguments()
    # A class from outside the versioned packages: its source could change unseen.
    prepared = export_cache.prepare(response, gain, x, 1.0, directory=tmp_path)
    assert prepared.status.startswith("uncached: cannot describe tests.test_export_cache.")
    assert_same(prepared(gain, x, 1.0), reference(gain, x, 1.0))
    assert not list(tmp_path.iterdir())
    with pytest.raises(export_cache._NotDescribable):
        export_cache.describe(lambda y: y)
    scale = 2.0
    with pytest.raises(export_cache._NotDescribable):
        export_cache.describe(lambda y: scale * y)
    assert export_cache.describe(jnp.sin).startswith("function:jax")
    assert export_cache.describe(jax.nn.relu) == "function:jax._src.nn.functions.relu"


def with_callback(gain, x, scale):
    jax.debug.callback(lambda v: None, x)
    return response(gain, x, scale)


def test_what_cannot_be_exported_is_traced_as_usual(trusted, tmp_path):
    gain, x = small_arguments()
    prepared = export_cache.prepare(with_callback, gain, x, 1.0, directory=tmp_path)
    assert prepared.status.startswith("uncached: ")
    assert_same(prepared(gain, x, 1.0), reference(gain, x, 1.0))
    assert not list(tmp_path.glob("*.jaxexport"))


def test_damaged_file_is_replaced(trusted, monkeypatch, tmp_path):
    gain, x = small_arguments()
    export_cache.prepare(response, gain, x, 1.0, directory=tmp_path)
    (path,) = tmp_path.glob("*.jaxexport")
    path.write_bytes(b"not an export")
    fresh_process(monkeypatch)
    prepared = export_cache.prepare(response, gain, x, 1.0, directory=tmp_path)
    assert prepared.status == "stored"
    assert_same(prepared(gain, x, 1.0), reference(gain, x, 1.0))
    fresh_process(monkeypatch)
    assert export_cache.prepare(response, gain, x, 1.0, directory=tmp_path).status == "hit"


def test_without_directory_is_filter_jit():
    gain, x = small_arguments()
    prepared = export_cache.prepare(response, gain, x, 1.0, directory=None)
    assert prepared.status == "off"
    assert_same(prepared(gain, x, 1.0), reference(gain, x, 1.0))


def test_unwritable_directory_is_reported_not_raised(trusted, tmp_path):
    gain, x = small_arguments()
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    prepared = export_cache.prepare(response, gain, x, 1.0, directory=blocker / "cache")
    assert prepared.status.startswith(f"uncached: cannot write {blocker / 'cache'}")
    assert_same(prepared(gain, x, 1.0), reference(gain, x, 1.0))


class PlantedPayload:
    """Unpickling this creates `marker`: what anyone who can write the cache directory could
    plant in it to run code as its user."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def exported_program(function, *args) -> bytes:
    """A valid serialized export of `function`'s flattened call, to plant beside a payload."""
    dynamic, static = eqx.partition(args, eqx.is_array)
    leaves, in_tree = jax.tree.flatten(dynamic)

    def flat_function(*leaves):
        return jax.tree.leaves(function(*eqx.combine(jax.tree.unflatten(in_tree, leaves), static)))

    return bytes(jax.export.export(jax.jit(flat_function))(*leaves).serialize())


def test_planted_pickle_is_not_run(trusted, monkeypatch, tmp_path, capsys):
    gain, x = small_arguments()
    path = tmp_path / f"{export_cache.cache_key(response, (gain, x, 1.0))}.jaxexport"
    marker = tmp_path / "marker"
    payload = pickle.dumps(PlantedPayload(marker))
    program = exported_program(response, gain, x, 1.0)
    # A payload in each place a tree structure could be taken from: an archive holding a
    # program and a pickle, and the tree slot of an entry, under a valid digest.
    with open(path, "wb") as file:
        np.savez(
            file,
            exported=np.frombuffer(program, np.uint8),
            out_tree=np.frombuffer(payload, np.uint8),
        )
    prepared = export_cache.prepare(response, gain, x, 1.0, directory=tmp_path)
    assert not marker.exists()
    assert prepared.status == "stored"
    assert_same(prepared(gain, x, 1.0), reference(gain, x, 1.0))

    fresh_process(monkeypatch)
    path.write_bytes(export_cache._entry(payload, program))
    prepared = export_cache.prepare(response, gain, x, 1.0, directory=tmp_path)
    assert not marker.exists()
    assert prepared.status == "stored"
    assert_same(prepared(gain, x, 1.0), reference(gain, x, 1.0))
    assert len(capsys.readouterr().err.splitlines()) == 2  # one line per planted entry


def test_tree_classes_come_only_from_the_allowed_modules():
    assert export_cache._find_class("builtins:NoneType") is type(None)
    # A class is written by the module that defines it (where equinox keeps Module).
    module = eqx.Module.__module__
    assert export_cache._find_class(f"{module}:{eqx.Module.__qualname__}") is eqx.Module
    for name in (
        "subprocess:Popen",  # outside the allowed packages
        "builtins:eval",  # not a class
        "builtins:object",  # a builtin that trees do not hold
        "numpy:testing.__builtins__",  # a dunder name on the way
        "robust_adp.app._export_cache:os.system",  # a function reached through a module
    ):
        with pytest.raises(ValueError, match="not a class"):
            export_cache._find_class(name)


@pytest.mark.parametrize("where", ["tree", "program"])
def test_modified_entry_is_not_used(trusted, monkeypatch, tmp_path, capsys, where):
    gain, x = small_arguments()
    export_cache.prepare(response, gain, x, 1.0, directory=tmp_path)
    (path,) = tmp_path.glob("*.jaxexport")
    data = bytearray(path.read_bytes())
    tree_start = data.index(b"\n") + 1
    offset = tree_start + 2 if where == "tree" else (data.index(b"\n", tree_start) + len(data)) // 2
    data[offset] ^= 0x01
    path.write_bytes(data)
    capsys.readouterr()

    fresh_process(monkeypatch)
    prepared = export_cache.prepare(response, gain, x, 1.0, directory=tmp_path)
    assert prepared.status == "stored"  # traced afresh, as on a miss
    assert_same(prepared(gain, x, 1.0), reference(gain, x, 1.0))
    (line,) = capsys.readouterr().err.splitlines()
    assert line.startswith(f"warning: cache entry {path} not used (")
    assert "sha256" in line
    fresh_process(monkeypatch)
    assert export_cache.prepare(response, gain, x, 1.0, directory=tmp_path).status == "hit"
    assert capsys.readouterr().err == ""


def test_directory_others_can_write_is_not_used(trusted, tmp_path):
    gain, x = small_arguments()
    tmp_path.chmod(0o777)
    prepared = export_cache.prepare(response, gain, x, 1.0, directory=tmp_path)
    assert prepared.status == f"uncached: {tmp_path}: writable by others (mode 0777)"
    assert_same(prepared(gain, x, 1.0), reference(gain, x, 1.0))
    assert not list(tmp_path.iterdir())


@pytest.mark.parametrize("problem", ["others", "group", "owner"])
def test_cli_refuses_a_cache_directory_that_is_not_private(
    problem, configs_dir, tmp_path, monkeypatch
):
    cache = tmp_path / "cache"
    cache.mkdir(mode=0o700)
    if problem == "others":
        cache.chmod(0o777)
        expected = "writable by others (mode 0777)"
    elif problem == "group":
        cache.chmod(0o770)
        expected = "writable by its group (mode 0770)"
    else:  # as if another user had made it: this process runs as another uid
        uid = os.geteuid()
        monkeypatch.setattr(os, "geteuid", lambda: uid + 1)
        expected = f"owned by uid {uid}, not by this user (uid {uid + 1})"
    out = tmp_path / "run"
    args = ["run", str(configs_dir / "arm_rise.toml"), "--set", "sim.t1=0.05", "--out", str(out)]
    result = CliRunner().invoke(main, args, env={"ROBUST_ADP_CACHE": str(cache)})
    assert result.exit_code == 2, result.output
    assert result.stderr.splitlines() == [
        f"error: ROBUST_ADP_CACHE {cache}: {expected}; make it a private directory of your own "
        '(chmod 700) or set ROBUST_ADP_CACHE="" to turn caching off'
    ]
    # Refused before any work: nothing simulated, nothing cached.
    assert result.stdout == ""
    assert not out.exists()
    assert not list(cache.iterdir())
    assert jax.config.jax_compilation_cache_dir != str(cache)


def test_cli_creates_a_missing_cache_directory_private(tmp_path, monkeypatch):
    cache = tmp_path / "new" / "cache"
    settings = {}
    # Record JAX's settings rather than change them for the rest of the tests.
    monkeypatch.setattr(jax.config, "update", lambda name, value: settings.update({name: value}))
    monkeypatch.setenv("ROBUST_ADP_CACHE", str(cache))
    monkeypatch.setenv("EQX_ON_ERROR", "raise")
    assert _setup_jax() == cache / "exported"
    assert settings["jax_compilation_cache_dir"] == str(cache)
    assert cache.is_dir() and (cache.stat().st_mode & 0o777) == 0o700


# --- The sweep and tuning engines through the cache --------------------------------------------

PD_ARM = CONFIGS / "arm_pd.toml"


@pytest.fixture
def engine_cache(monkeypatch, tmp_path):
    """A cache directory for the engines, with Equinox's checks as NaNs as the command line
    sets them before anything is traced (host callbacks cannot be exported). JAX's in-memory
    traces of earlier tests hold the checks as callbacks, so they are cleared before and
    after."""
    import equinox._errors

    jax.clear_caches()
    monkeypatch.setattr(equinox._errors, "EQX_ON_ERROR", "nan")
    yield tmp_path
    jax.clear_caches()


def _no_tracing(*args, **kwargs):
    raise AssertionError("traced although its entry was stored")


def _same_data(a, b):
    assert sorted(a.data_vars) == sorted(b.data_vars)
    for name in a.data_vars:
        np.testing.assert_array_equal(a[name].values, b[name].values)


def test_a_sweep_is_traced_once_for_both_devices_and_loaded_bit_for_bit(monkeypatch, engine_cache):
    study = load_config(PD_ARM, ["sim.t1=0.2"])
    axes = [Grid("controller.kd", [50.0, 60.0, 70.0, 80.0])]

    def run():
        return labelled(radp.sweep(study.loop, axes, sim=study.sim, metrics=study.metrics))

    fresh_process(monkeypatch)
    plain = run()  # no directory: eqx.filter_jit, as before the cache
    export_cache.set_directory(engine_cache)
    fresh_process(monkeypatch)
    original = export_cache.jit_call
    statuses = []

    def traced(function, status, args=None, what=""):
        statuses.append(status)
        return original(function, status, args, what)

    monkeypatch.setattr(export_cache, "jit_call", traced)
    stored = run()
    assert not statuses
    # The lockstep batch of each of the two devices: one entry, traced once.
    assert len(list(engine_cache.glob("*.jaxexport"))) == 1
    assert len(export_cache._PREPARED) == len(jax.local_devices()) == 2
    fresh_process(monkeypatch)
    monkeypatch.setattr(export_cache.jax.export, "export", _no_tracing)
    loaded = run()
    _same_data(stored, plain)
    _same_data(loaded, plain)


def test_a_tuning_is_loaded_bit_for_bit(monkeypatch, engine_cache):
    study = load_config(PD_ARM, ["sim.t1=0.2"])

    def run():
        return tune(
            study.loop,
            [TuneParameter("controller.kd.0", lower=10.0, upper=500.0, log=True, name="kd1")],
            MetricObjective({"rmse": 1.0, "energy": 0.1}, normalise=True),
            sim=study.sim,
            metrics=study.metrics,
            gradient="forward",
            iterations=2,
        )

    fresh_process(monkeypatch)
    plain = run()
    export_cache.set_directory(engine_cache)
    fresh_process(monkeypatch)
    stored = run()
    # One function: the loss with its gradient, which also gives the terms that normalise
    # the objective (its scale is an array argument).
    assert len(list(engine_cache.glob("*.jaxexport"))) == 1
    fresh_process(monkeypatch)
    monkeypatch.setattr(export_cache.jax.export, "export", _no_tracing)
    loaded = run()
    for result in (stored, loaded):
        assert [h.loss for h in result.history] == [h.loss for h in plain.history]
        assert [h.gradient for h in result.history] == [h.gradient for h in plain.history]
        assert result.best == plain.best


def test_use_cache_sets_up_both_caches_in_a_private_directory(tmp_path, monkeypatch):
    settings = {}
    # Record JAX's settings rather than change them for the rest of the tests.
    monkeypatch.setattr(jax.config, "update", lambda name, value: settings.update({name: value}))
    monkeypatch.setenv("EQX_ON_ERROR", "raise")
    cache = tmp_path / "new" / "cache"
    assert robust_adp.app.use_cache(cache) == cache
    assert (cache.stat().st_mode & 0o777) == 0o700
    assert settings["jax_compilation_cache_dir"] == str(cache)
    assert settings["jax_enable_x64"] is True
    assert export_cache.configured_directory() == cache / "exported"

    shared = tmp_path / "shared"
    shared.mkdir()
    shared.chmod(0o777)
    settings.clear()
    with pytest.raises(ValueError, match=r"^cache directory .*shared: writable by others"):
        robust_adp.app.use_cache(shared)
    assert settings == {}
    assert export_cache.configured_directory() == cache / "exported"


# --- User code: described by its source ---------------------------------------------------------

USER_MODULE = """
import equinox as eqx
import jax.numpy as jnp

GAIN = {gain}


class Output(eqx.Module):
    y: object


def helper(x):
    return GAIN * jnp.sin(x)


def field(x):
    return Output({body})
"""


def _import_file(name, path):
    """`path` imported as module `name`, as a config's plugin file is (`config._plugins`)."""
    import importlib.util
    import sys

    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def user_modules(tmp_path):
    """A plugin file, importable under names of the test's choosing (removed afterwards)."""
    import sys

    names = []

    def load(name, gain=2.0, folder="plugin", body="helper(x)"):
        path = tmp_path / folder / "user_field.py"
        path.parent.mkdir(exist_ok=True)
        path.write_text(USER_MODULE.format(gain=gain, body=body))
        names.append(name)
        return _import_file(name, path)

    yield load
    for name in names:
        sys.modules.pop(name, None)


def test_user_code_is_described_by_its_source_not_its_module_name(user_modules, tmp_path):
    first = user_modules("user_field_a")
    described = export_cache.describe(first.field)
    # The same file under another (private) name, as a plugin loader may choose.
    again = user_modules("_radp_plugin_1.user_field")
    assert export_cache.describe(again.field) == described
    assert described.startswith("function:user:")
    assert "user_field_a" not in described
    # Its module's other functions differ by name, and another source by its digest.
    assert export_cache.describe(first.helper) != described
    edited = user_modules("user_field_b", gain=3.0)  # the file rewritten, a constant changed
    assert export_cache.describe(edited.field) != described
    # `first` still runs the old source, which its file no longer holds: not describable.
    with pytest.raises(export_cache._NotDescribable, match="does not run what its source"):
        export_cache.describe(first.field)
    # Nor is a module whose constant was changed at run time.
    edited.GAIN = 4.0
    with pytest.raises(export_cache._NotDescribable, match="does not run what its source"):
        export_cache.describe(edited.field)
    # Nor one whose function was edited in its file since (its constants unchanged).
    body = user_modules("user_field_f", gain=3.0)
    assert export_cache.describe(body.field) == export_cache.describe(
        user_modules("user_field_g", gain=3.0).field
    )
    user_modules("user_field_h", gain=3.0, body="helper(x) + 1.0")
    with pytest.raises(export_cache._NotDescribable, match="does not run what its source"):
        export_cache.describe(body.field)


def test_a_user_module_is_described_with_its_imports(user_modules, tmp_path):
    module = user_modules("user_field_c")
    (tmp_path / "plugin" / "user_helpers.py").write_text("SCALE = 1.0\n")
    helpers = _import_file("user_helpers", tmp_path / "plugin" / "user_helpers.py")
    try:
        module.helpers = helpers  # as `import user_helpers` at its top would
        before = export_cache.describe(module.field)
        (tmp_path / "plugin" / "user_helpers.py").write_text("SCALE = 2.0\n")
        _import_file("user_helpers", tmp_path / "plugin" / "user_helpers.py")
        module.helpers = __import__("sys").modules["user_helpers"]
        assert export_cache.describe(module.field) != before
    finally:
        __import__("sys").modules.pop("user_helpers", None)


def test_a_user_class_in_the_output_tree_comes_back_from_its_described_module(
    user_modules, monkeypatch, tmp_path
):
    module = user_modules("user_field_d")
    cache = tmp_path / "cache"
    x = jnp.linspace(0.0, 1.0, 4)
    fresh_process(monkeypatch)
    stored = export_cache.prepare(module.field, x, directory=cache)
    assert stored.status == "stored"
    fresh_process(monkeypatch)
    monkeypatch.setattr(export_cache.jax.export, "export", _no_tracing)
    loaded = export_cache.prepare(module.field, x + 1.0, directory=cache)
    assert loaded.status == "hit"
    out = loaded(module.field, x + 1.0)
    assert type(out) is module.Output
    np.testing.assert_array_equal(np.asarray(out.y), 2.0 * np.sin(np.asarray(x + 1.0)))
    # The class is named by its module's description: an unknown one names no class.
    name = export_cache._class_name(module.Output)
    assert name.startswith("user:")
    assert export_cache._find_class(name) is module.Output
    token, _, qualname = name.removeprefix("user:").rpartition(":")
    with pytest.raises(ValueError, match="not a class"):
        export_cache._find_class(f"user:{'0' * 64}/:{qualname}")
    with pytest.raises(ValueError, match="not a class"):
        export_cache._find_class(f"user:{token}:helper")  # a function, not a class


def test_user_code_built_at_run_time_is_not_described(user_modules):
    import types

    module = user_modules("user_field_e")
    # A function made at run time under the name of one its module holds.
    made = types.FunctionType(module.helper.__code__, vars(module), "field")
    made.__qualname__ = "field"
    with pytest.raises(export_cache._NotDescribable, match="not what its module holds"):
        export_cache.describe(made)
    counter = [0]

    def counted(x):
        counter[0] += 1
        return x

    with pytest.raises(export_cache._NotDescribable, match="closure"):
        export_cache.describe(counted)
    with pytest.raises(export_cache._NotDescribable, match="lambda"):
        export_cache.describe(lambda x: x)


@pytest.mark.slow
@pytest.mark.ci
def test_a_plugin_config_hits_the_cache_in_a_new_process_and_misses_once_edited(tmp_path):
    """`robust-adp run` of a config with a plugin file: the second process loads the traced
    solve (`hit`) and gives the first's numbers; after an edit of the plugin the next process
    traces afresh (`stored`) and simulates the edited plant."""
    import json
    import subprocess
    import sys

    from . import _pendulum

    config = _pendulum.write(tmp_path / "user")
    cache = tmp_path / "cache"

    def run(name):
        out = tmp_path / name
        proc = subprocess.run(
            [sys.executable, "-P", "-m", "robust_adp.app.cli", "run", str(config), "--no-figures"]
            + ["--quiet", "--out", str(out)],
            capture_output=True,
            text=True,
            timeout=600,
            env={**os.environ, "ROBUST_ADP_CACHE": str(cache)},
        )
        assert proc.returncode == 0, proc.stderr
        return json.loads((out / "metrics.json").read_text())

    first, again = run("first"), run("again")
    assert first["executable_cache"] == {"solve": "stored"}
    assert again["executable_cache"] == {"solve": "hit"}
    assert again["rmse"] == first["rmse"] and again["energy"] == first["energy"]
    plugin = tmp_path / "user" / "pendulum.py"
    plugin.write_text(plugin.read_text().replace("GRAVITY = 9.81", "GRAVITY = 1.62"))
    edited = run("edited")
    assert edited["executable_cache"] == {"solve": "stored"}
    assert edited["energy"] != first["energy"]
