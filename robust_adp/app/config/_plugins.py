"""Components from the user's own code: `plugins = [...]` and `kind = "module:Class"`.

A config may list modules to import before it is built (`plugins = ["mypkg.systems"]`, or a
Python file relative to the config, `plugins = ["pendulum.py"]`); such a module registers its
components by adding them to the registries (`robust_adp.plants.PLANTS["pendulum"] =
Pendulum`). A table may also name a class directly by import path, `kind =
"mypkg.systems:Pendulum"`. Either way the config runs that code, as any program importing it
would: a config is a program, to be run only from a source one trusts.

A plugin file is imported as the module `PLUGIN_PREFIX + stem` (`_robust_adp_plugin_pendulum`
for `pendulum.py`), a name no library has, so that it never takes the place of one in
`sys.modules`; `"pendulum:Pendulum"` still names its class. A file whose stem names a module
that could be imported from elsewhere (a built-in, an installed library, anything on `sys.path`
but the file's own folder: `zarr.py`) is refused, as `"zarr:..."` would be ambiguous.
"""

import importlib
import importlib.machinery
import importlib.util
import os
import sys
from pathlib import Path
from types import ModuleType

from ._load import ConfigError

PLUGIN_PREFIX = "_robust_adp_plugin_"


def _one_line(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return f"{type(error).__name__}: {text[0]}" if text else type(error).__name__


def _folder(entry: str) -> Path | None:
    try:
        return Path(entry or os.getcwd()).resolve()
    except (OSError, RuntimeError):
        return None


def _elsewhere(name: str, folder: Path) -> str | None:
    """Where a module `name` would be imported from other than `folder` (None if nowhere): a
    built-in module, one already imported, or one that a finder of `sys.meta_path` finds (the
    path finder searching `sys.path` without `folder`)."""
    if name in sys.builtin_module_names:
        return "a built-in module"
    if name in sys.modules:
        return getattr(sys.modules[name], "__file__", None) or "an imported module"
    path = [entry for entry in sys.path if _folder(entry) != folder]
    for finder in sys.meta_path:
        find_spec = getattr(finder, "find_spec", None)
        if find_spec is None:
            continue
        try:
            is_path_finder = finder is importlib.machinery.PathFinder
            spec = find_spec(name, path if is_path_finder else None)
        except Exception:  # a finder that cannot answer for this name finds nothing
            continue
        if spec is not None:
            return spec.origin if spec.origin not in (None, "built-in", "frozen") else name
    return None


def _import_file(key: str, file: Path) -> ModuleType:
    """Import a plugin file as the module `PLUGIN_PREFIX + stem` (where `kind = "stem:Class"`
    finds it), refusing a stem that another plugin file has or that names a module found
    elsewhere (`_elsewhere`)."""
    stem = file.stem
    if not file.is_file():
        raise ConfigError(f"{key}: no such file {file}")
    if "." in stem:
        raise ConfigError(f"{key}: {file.name}: a plugin file's name has no dot before .py")
    name = PLUGIN_PREFIX + stem
    loaded = sys.modules.get(name)
    if loaded is not None:
        if Path(getattr(loaded, "__file__", "") or "").resolve() == file.resolve():
            return loaded
        raise ConfigError(
            f"{key}: a plugin file {file.name} is already imported from {loaded.__file__}"
        )
    other = _elsewhere(stem, file.resolve().parent)
    if other is not None:
        raise ConfigError(
            f"{key}: {file.name} has the name of the module {stem!r} ({other}); "
            "rename the plugin file"
        )
    spec = importlib.util.spec_from_file_location(name, file)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except KeyboardInterrupt:
        del sys.modules[name]
        raise
    except BaseException as error:  # SystemExit too: a plugin does not end the command
        del sys.modules[name]
        raise ConfigError(f"{key}: importing {file} raised {_one_line(error)}") from None
    return module


def _import_module(key: str, name: str) -> ModuleType:
    """The module `name`: a plugin file's (by its stem), else imported."""
    plugin = sys.modules.get(PLUGIN_PREFIX + name)
    if plugin is not None:
        return plugin
    try:
        return importlib.import_module(name)
    except KeyboardInterrupt:
        raise
    except ImportError as error:
        raise ConfigError(f"{key}: cannot import {name!r} ({error})") from None
    except BaseException as error:
        raise ConfigError(f"{key}: importing {name!r} raised {_one_line(error)}") from None


def load_plugins(plugins, directory: Path | None = None) -> None:
    """Import every entry of a config's `plugins` list: a module name, or a `.py` file
    (relative to `directory`, the config's folder)."""
    if not isinstance(plugins, list) or not all(isinstance(p, str) and p for p in plugins):
        raise ConfigError("plugins: must be a list of module names or .py files")
    for i, entry in enumerate(plugins):
        key = f"plugins.{i}"
        if entry.endswith(".py"):
            file = Path(entry)
            _import_file(key, file if directory is None else directory / file)
        else:
            _import_module(key, entry)


def is_import_path(kind: str) -> bool:
    return ":" in kind


def _resolve(key: str, reference: str):
    module_name, _, attribute = reference.partition(":")
    if not module_name or not attribute:
        raise ConfigError(f"{key}: {reference!r} is not of the form 'module:name'")
    module = _import_module(key, module_name)
    target = module
    for part in attribute.split("."):
        if not hasattr(target, part):
            raise ConfigError(f"{key}: module {module_name!r} has no {attribute!r}")
        target = getattr(target, part)
    return target


def import_function(key: str, reference: str):
    """The function `"module:function"` names (a user plant's `M`, say)."""
    target = _resolve(key, reference)
    if not callable(target) or isinstance(target, type):
        raise ConfigError(f"{key}: {reference} is not a function")
    return target


def import_kind(path: str, kind: str, base: type) -> type:
    """The class `kind = "module:Class"` names, checked to be a `base`."""
    key = f"{path}.kind"
    target = _resolve(key, kind)
    if not (isinstance(target, type) and issubclass(target, base)):
        raise ConfigError(f"{key}: {kind} is not a subclass of {base.__name__}")
    return target
