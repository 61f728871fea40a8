"""Components from the user's own code: `plugins = [...]` and `kind = "module:Class"`.

A config may list modules to import before it is built (`plugins = ["mypkg.systems"]`, or a
Python file relative to the config, `plugins = ["pendulum.py"]`); such a module registers its
components by adding them to the registries (`robust_adp.plants.PLANTS["pendulum"] =
Pendulum`). A table may also name a class directly by import path, `kind =
"mypkg.systems:Pendulum"`. Either way the config runs that code, as any program importing it
would: a config is a program, to be run only from a source one trusts.
"""

import importlib
import importlib.util
import sys
from pathlib import Path

from ._load import ConfigError


def _one_line(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return f"{type(error).__name__}: {text[0]}" if text else type(error).__name__


def _import_file(key: str, file: Path):
    """Import a plugin file as the module named by its stem (so `kind = "stem:Class"` finds
    it), refusing a stem already taken by another module."""
    name = file.stem
    if not file.is_file():
        raise ConfigError(f"{key}: no such file {file}")
    loaded = sys.modules.get(name)
    if loaded is not None:
        if Path(getattr(loaded, "__file__", "") or "").resolve() == file.resolve():
            return loaded
        raise ConfigError(f"{key}: a module named {name!r} is already imported from elsewhere")
    spec = importlib.util.spec_from_file_location(name, file)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except Exception as error:
        del sys.modules[name]
        raise ConfigError(f"{key}: importing {file} raised {_one_line(error)}") from None
    return module


def _import_module(key: str, name: str):
    try:
        return importlib.import_module(name)
    except ImportError as error:
        raise ConfigError(f"{key}: cannot import {name!r} ({error})") from None
    except Exception as error:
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
