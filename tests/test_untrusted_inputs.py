"""Inputs from places one may not trust, beyond the one-line refusals of tests/test_bad_inputs.py:
the working directory of `python -m robust_adp`, plugins that interrupt their import or take a
library's name, descriptions holding terminal escapes, a FIFO planted in the traced-solve cache,
and a Monte Carlo draw long enough to need saying so.
"""

import os
import subprocess
import sys
import threading
import time
from types import SimpleNamespace

import jax.numpy as jnp
import pytest
from click.testing import CliRunner

from robust_adp.app.cli import main
from robust_adp.app.config import load_config
from robust_adp.app.config._plugins import PLUGIN_PREFIX

from .conftest import CONFIGS, ROOT

ARM = CONFIGS / "arm_rise.toml"


def invoke(args):
    return CliRunner().invoke(main, [str(a) for a in args], env={"ROBUST_ADP_CACHE": ""})


# --- python -m robust_adp -------------------------------------------------------------------


def test_python_m_robust_adp_imports_nothing_from_the_working_directory(tmp_path):
    """As the console script: `./click.py` and `./numpy.py` (imported by the package and its
    command line) and a `./robust_adp/` without `__init__.py` are never imported."""
    marker = tmp_path / "decoy-ran"
    decoy = f"open({str(marker)!r}, 'w').close()\nraise SystemExit('a decoy was imported')\n"
    for name in ("click.py", "numpy.py", "jax.py"):
        (tmp_path / name).write_text(decoy)
    (tmp_path / "robust_adp").mkdir()
    (tmp_path / "robust_adp" / "cli.py").write_text(decoy)
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)
    for module in ("robust_adp", "robust_adp.app.cli"):
        process = subprocess.run(
            [sys.executable, "-m", module, "--version"],
            cwd=tmp_path,
            env={**os.environ, "PYTHONPATH": path, "ROBUST_ADP_CACHE": ""},
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert not marker.exists(), process.stderr
        assert process.returncode == 0, process.stderr
        assert "version 0.1.0" in process.stdout


def test_only_the_interpreters_module_option_takes_the_working_directory_off():
    from robust_adp import _safe_path

    def module(*args):
        saved = sys.orig_argv
        sys.orig_argv = ["python", *args]
        try:
            return _safe_path._module_run_as_main()
        finally:
            sys.orig_argv = saved

    assert module("-m", "robust_adp", "run") == "robust_adp"
    assert module("-Im", "robust_adp.app.cli") == "robust_adp.app.cli"
    assert module("-W", "ignore", "-mrobust_adp") == "robust_adp"
    assert module("-X", "dev", "-B", "-m", "robust_adp") == "robust_adp"
    assert module("script.py", "-m", "robust_adp") is None
    assert module("-c", "import robust_adp", "-m", "robust_adp") is None


# --- plugins --------------------------------------------------------------------------------

PLUGIN = """
from robust_adp.disturbances import DISTURBANCES, SinusoidalDisturbance

DISTURBANCES["{kind}"] = SinusoidalDisturbance


def doubled(x):
    return 2 * x
"""


def _config(directory, body: str):
    path = directory / "study.toml"
    path.write_text(f'extends = "{ARM.as_posix()}"\n{body}')
    return path


@pytest.fixture
def plugins(tmp_path):
    """Forget the plugin modules and registry entries the test adds."""
    from robust_adp import disturbances

    before, modules = dict(disturbances.DISTURBANCES), set(sys.modules)
    yield tmp_path
    disturbances.DISTURBANCES.clear()
    disturbances.DISTURBANCES.update(before)
    for name in set(sys.modules) - modules:
        if name.startswith(PLUGIN_PREFIX):
            del sys.modules[name]


def test_a_plugin_file_is_a_private_module_that_stem_references_name(plugins):
    from robust_adp.disturbances import DISTURBANCES

    (plugins / "helpers.py").write_text(PLUGIN.format(kind="helped"))
    load_config(_config(plugins, 'plugins = ["helpers.py"]\n'))
    assert "helped" in DISTURBANCES
    module = sys.modules[PLUGIN_PREFIX + "helpers"]
    assert "helpers" not in sys.modules  # the name stays free for a library
    assert module.__file__ == str(plugins / "helpers.py")
    assert module.doubled.__module__ == PLUGIN_PREFIX + "helpers"
    assert module.doubled.__qualname__ == "doubled"
    from robust_adp.app.config._plugins import import_function

    assert import_function("plant.M", "helpers:doubled") is module.doubled


def test_a_plugin_interrupted_while_importing_leaves_no_half_module(plugins):
    """Ctrl-C (KeyboardInterrupt) in a plugin's import: exit status 130 and one line; the
    plugin, fixed, then imports in the same process."""
    from robust_adp.disturbances import DISTURBANCES

    plugin = plugins / "slow.py"
    plugin.write_text("raise KeyboardInterrupt\n")
    path = _config(plugins, 'plugins = ["slow.py"]\n')
    out = plugins / "out"
    result = invoke(["run", path, "--out", out])
    assert result.exit_code == 130, result.output
    assert result.stderr == f"interrupted: {out} unchanged\n"
    assert PLUGIN_PREFIX + "slow" not in sys.modules and not out.exists()
    plugin.write_text(PLUGIN.format(kind="slowly"))
    load_config(path)
    assert "slowly" in DISTURBANCES


def test_a_plugin_named_like_a_library_on_the_path_is_refused_but_not_its_own_folder(
    plugins, monkeypatch
):
    (plugins / "json.py").write_text("")  # an imported module's name
    (plugins / "tabnanny.py").write_text("")  # one on sys.path, not imported
    for stem in ("json", "tabnanny"):
        path = _config(plugins, f'plugins = ["{stem}.py"]\n')
        result = invoke(["run", path, "--out", plugins / "out"])
        assert result.exit_code == 2, result.output
        assert result.stderr.startswith(f"error: plugins.0: {stem}.py has the name of the module")
    # The plugin's own folder on sys.path (the working directory of `python -c`, say) finds
    # the plugin itself: not another module.
    from robust_adp.disturbances import DISTURBANCES

    (plugins / "mine.py").write_text(PLUGIN.format(kind="mine"))
    monkeypatch.syspath_prepend(str(plugins))
    load_config(_config(plugins, 'plugins = ["mine.py"]\n'))
    assert "mine" in DISTURBANCES


# --- what is printed ------------------------------------------------------------------------


def test_compare_prints_a_descriptions_terminal_escapes_as_text(tmp_path, monkeypatch):
    import robust_adp.app._compare

    def run_config(study, **options):
        metrics = {"status": "ok", "rmse": 1.0, "energy": 2.0, "wall_time_s": 0.0}
        return SimpleNamespace(config=study, metrics=metrics)

    monkeypatch.setattr(robust_adp.app._compare, "run_config", run_config)
    monkeypatch.setattr(robust_adp.app._compare, "write_files", lambda run, out, **kwargs: None)
    retitle = "\x1b]0;owned\x07"  # OSC 0: set the terminal's title
    configs = []
    for name in ("a", "b"):
        path = tmp_path / f"{name}.toml"
        path.write_text(
            f'extends = "{ARM.as_posix()}"\ndescription = "{name} \\u001b]0;owned\\u0007"\n'
        )
        configs.append(path)
    result = invoke(["compare", *configs, "--quiet", "--no-figures", "--out", tmp_path / "out"])
    assert result.exit_code == 0, result.output
    assert "\x1b" not in result.output and "\x07" not in result.output
    assert f"a.toml (a {retitle.encode('unicode_escape').decode()})" in result.stdout


# --- the traced-solve cache -----------------------------------------------------------------


def test_a_fifo_planted_as_a_cache_entry_is_set_aside_not_read(tmp_path, capfd):
    from robust_adp.app import _export_cache

    directory = tmp_path / "cache"
    directory.mkdir(mode=0o700)
    argument = jnp.arange(3.0)
    first = _export_cache.prepare(jnp.sin, argument, directory=directory)
    assert first.status == "stored", first.status
    (entry,) = directory.glob("*.jaxexport")
    entry.unlink()
    os.mkfifo(entry)
    _export_cache._EXPORTED.clear()
    _export_cache._PREPARED.clear()
    prepared = []
    worker = threading.Thread(
        target=lambda: prepared.append(
            _export_cache.prepare(jnp.sin, argument, directory=directory)
        ),
        daemon=True,
    )
    began = time.perf_counter()
    worker.start()
    worker.join(timeout=60)
    if worker.is_alive():  # release the reader, or the test process never ends
        with open(entry, "wb"):
            pass
        pytest.fail("preparing the call waited for the FIFO's writer")
    assert time.perf_counter() - began < 60
    assert prepared[0].status == "stored"
    assert entry.is_file() and not entry.is_fifo()
    assert "FIFO, not a regular file" in capfd.readouterr().err


def test_a_fifo_planted_in_the_compilation_cache_is_removed_before_jax_reads(tmp_path):
    """JAX reads its own cache entries with a plain read, which a FIFO would block forever: the
    process that sets the cache up removes every entry of JAX's naming that is not a regular
    file (a FIFO, a link to a device), with one warning line each, and keeps the rest."""
    cache = tmp_path / "cache"
    cache.mkdir(mode=0o700)
    fifo = cache / "jit_solve-0123abcd-cache"
    os.mkfifo(fifo)
    device = cache / "jit_solve-0123abcd-atime"
    device.symlink_to("/dev/zero")
    kept = cache / "jit_other-4567-cache"
    kept.write_bytes(b"entry")
    unrelated = cache / "notes.fifo"
    os.mkfifo(unrelated)
    script = (
        "import sys; from robust_adp.engine import configure_jax; configure_jax(cache=sys.argv[1])"
    )
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)
    done = subprocess.run(
        [sys.executable, "-c", script, str(cache)],
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": path},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert not fifo.exists() and not device.is_symlink()
    assert kept.read_bytes() == b"entry" and unrelated.is_fifo()
    warnings = [line for line in done.stderr.splitlines() if "not a regular file" in line]
    assert len(warnings) == 2 and all(str(cache) in line for line in warnings), done.stderr


# --- local Dask workers ---------------------------------------------------------------------


def test_local_dask_workers_beyond_the_cores_need_forcing():
    from robust_adp.app.sweep._dask import parse_address

    cores = os.cpu_count() or 1
    assert parse_address(f"local:{cores}") == ("local", cores)
    with pytest.raises(ValueError, match=f"more workers than the {cores} cores"):
        parse_address(f"local:{cores + 1}")
    assert parse_address("local:100000", force=True) == ("local", 100000)


# --- a long Monte Carlo draw ----------------------------------------------------------------


def test_a_draw_of_many_variants_is_announced_before_it_is_made(tmp_path, monkeypatch):
    from robust_adp.app.sweep import _chunks, _tasks

    spec = tmp_path / "spec.toml"
    spec.write_text(
        f'name = "many"\nbase = "{ARM.as_posix()}"\n[monte_carlo]\nsamples = 12\n'
        '[[monte_carlo.param]]\npath = "initial.q.0"\nuniform = [0.0, 1.0]\n'
    )
    said = []
    real_plan = _tasks.plan_sweep

    def plan_sweep(*args, **kwargs):
        said.append("drawing")
        return real_plan(*args, **kwargs)

    monkeypatch.setattr(_tasks, "ANNOUNCED_VARIANTS", 10)
    monkeypatch.setattr(_tasks, "plan_sweep", plan_sweep)
    monkeypatch.setattr(_chunks, "run_task", lambda *args: pytest.fail("a block ran"))
    with pytest.raises(pytest.fail.Exception):
        _chunks.run_sweep(spec, tmp_path / "out", echo=said.append)
    assert said[:2] == ["sweep many: drawing and checking 12 variants per base ...", "drawing"]
    said.clear()
    monkeypatch.setattr(_tasks, "ANNOUNCED_VARIANTS", 12)  # not more than it: not announced
    with pytest.raises(pytest.fail.Exception):
        _chunks.run_sweep(spec, tmp_path / "out2", echo=said.append)
    assert said[0] == "drawing"


def test_a_file_of_exactly_the_limit_is_read_and_one_byte_more_refused(tmp_path):
    from robust_adp._read_file import NotARegularFile, read_regular_file

    path = tmp_path / "input.toml"
    path.write_bytes(b"x" * 64)
    assert read_regular_file(path, 64) == b"x" * 64
    with pytest.raises(NotARegularFile, match="larger than 63 bytes"):
        read_regular_file(path, 63)
