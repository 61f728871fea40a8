"""A jit whose traced and lowered functions are kept on disk, so that a new process skips
tracing as JAX's persistent compilation cache lets it skip compiling.

JAX's persistent cache is keyed by the lowered program, so every process still traces and
lowers before it can look anything up, which for one closed-loop solve takes longer than
the rest of a cached CLI start (docs/performance.md). Here the key is computed from what
determines the trace instead:

- the arguments, walked field by field: the shape, dtype and weak type of every array, the
  value of everything else (`eqx.filter_jit`'s split between traced and static);
- the source of this package (a digest of every `.py` file in it) and the versions of the
  packages that trace it (JAX, diffrax, equinox, ...);
- a function or class from anywhere else (a plugin's `M`, a user's plant class) by its
  module's source (`_user_module`: a digest of its file, or of every file of its package, its
  place there, its qualified name and what it imports), never by the module's name, which
  the config loader chooses; a module that does not run what its file says (edited after it
  was imported, a top-level constant changed at run time) cannot be described;
- every JAX configuration value but the cache's own, Python's version, the device kind and
  count, `XLA_FLAGS`, and equinox's error mode.

A stored function is a `jax.export.Exported` of the flattened call (its own flatbuffer
serialization) with the output's tree structure as JSON: each node's class by module and
name, its auxiliary data as plain values. Loading reads data only, nothing is unpickled: a
class is looked up only among the already imported modules of this package and the versioned
ones, or, for a user class, among the modules this process imported and described for the
key (by their description, not their name), and must be a registered pytree node or a value
class the tree held when written: an entry cannot make this process import anything, nor
reach a module the caller's own code did not import. Anything the key cannot describe
faithfully (a lambda, a closure, a function made at run time, a module without a source
file; an object without a value repr) is not cached: the call is traced as usual. So is a
function that cannot be exported (host callbacks: a progress bar, equinox's checks in their
default `raise` mode), and an output whose tree structure holds values JSON cannot give
back.

Each entry records the sha256 of its contents when written (entries are written to a
temporary file, synced and renamed into place, so a reader sees a whole entry or none). An
entry that does not match it, or cannot be read back, is reported on stderr in one line and
traced afresh, as on a miss. The digest lives in the entry, so it detects damage, not a
forger: like JAX's persistent cache beside it, whose entries are machine code run as they
are, the directory must be private. `prepare` does not use a directory owned by another user
or writable by its group or others (`directory_problem`), and the CLI refuses such a cache
root before doing anything.
"""

from __future__ import annotations

import ast
import dataclasses
import enum
import functools
import hashlib
import importlib.metadata
import inspect
import json
import os
import stat
import sys
import tempfile
import threading
import types
from collections.abc import Callable
from pathlib import Path

import equinox as eqx
import jax
import jax.tree_util as jtu
import numpy as np

from .. import phases
from ..engine import NotARegularFile, PreparedCall, jit_call, read_regular_file, set_compiler

_FORMAT = "robust-adp-export-2"
# Packages whose code may run while tracing: a change in any of them changes the key.
_VERSIONED = (
    "jax",
    "jaxlib",
    "diffrax",
    "equinox",
    "optimistix",
    "lineax",
    "optax",
    "jaxtyping",
    "numpy",
    "ml_dtypes",
)
_PACKAGE = Path(__file__).resolve().parent.parent
_TRUSTED_MODULES = ("robust_adp", "builtins", *_VERSIONED)


class _NotDescribable(Exception):
    """An argument the cache key cannot describe."""


def _qualified_name(obj) -> str:
    """`module.qualname` of a function or class of a versioned package (whose source or
    version is part of every key), or `user:<source>:<qualname>` of one from anywhere else,
    described by its module's source (`_user_module`); raises `_NotDescribable` for one
    that is neither (built at run time, from a module without a source file, ...)."""
    module = getattr(obj, "__module__", None) or ""
    qualname = getattr(obj, "__qualname__", None) or ""
    if not qualname or "<" in qualname:  # a lambda, a function defined inside a function
        raise _NotDescribable(f"{module}.{qualname or type(obj).__name__}")
    if module.split(".")[0] in _TRUSTED_MODULES:
        return f"{module}.{qualname}"
    token = _user_module(module, f"{module}.{qualname}")
    found = _attribute_path(sys.modules[module], qualname)
    if found is not obj and not (
        callable(found) and callable(obj) and inspect.unwrap(found) is inspect.unwrap(obj)
    ):
        raise _NotDescribable(f"{module}.{qualname} (not what its module holds under that name)")
    return f"user:{token}:{qualname}"


def _attribute_path(namespace, qualname: str):
    """What `qualname` names in `namespace`, read with `vars`: nothing (no module
    `__getattr__`, no descriptor, no import) runs on the way; None if nothing."""
    found = namespace
    for part in qualname.split("."):
        if not part.isidentifier() or part.startswith("__") or not hasattr(found, "__dict__"):
            return None
        found = vars(found).get(part)
    return found


# The modules described by their source (`_user_module`), by their description (the last
# described, where two hold the same source): a class an output's tree structure names by a
# description is looked up only among these.
_USER_MODULES: dict[str, types.ModuleType] = {}


def _package_files(module) -> tuple[Path, list[Path]]:
    """The root and the source files that describe `module`: every `.py` file of the
    outermost regular package it belongs to (a folder with an `__init__.py`, imported as a
    package), else its own file alone."""
    file = Path(module.__file__).resolve()
    root, name = None, module.__name__
    if file.name != "__init__.py":
        name = name.rpartition(".")[0]
    while name:
        origin = getattr(sys.modules.get(name), "__file__", None)
        if not origin or Path(origin).name != "__init__.py":
            break
        root, name = Path(origin).resolve().parent, name.rpartition(".")[0]
    if root is None:
        return file.parent, [file]
    return root, sorted(p for p in root.rglob("*.py") if p.is_file())


def _stale(module, source: bytes, file: Path) -> bool:
    """Whether `module` does not run what `source` (its file as it is now) says: a function or
    method it defines whose code is not compiled from `source`, or a top-level name the
    source assigns a literal (`GRAVITY = 9.81`, a dict of lists) whose value differs (the
    file was edited after the module was imported, or the value was changed at run time)."""
    stack = [compile(source, str(file), "exec", dont_inherit=True)]
    codes = set()
    while stack:
        code = stack.pop()
        codes.add(code)  # code objects compare by their instructions and constants
        stack.extend(c for c in code.co_consts if isinstance(c, types.CodeType))
    namespace = vars(module)
    defined = [v for v in namespace.values() if getattr(v, "__module__", None) == module.__name__]
    for value in list(defined):
        if isinstance(value, type):
            defined.extend(vars(value).values())
    for value in defined:
        code = getattr(inspect.unwrap(value), "__code__", None) if callable(value) else None
        # Methods a decorator generates (a dataclass's `__init__`) come from elsewhere.
        if isinstance(code, types.CodeType) and Path(code.co_filename).resolve() == file:
            if code not in codes:
                return True
    literals = {}
    for node in ast.parse(source).body:
        target = node.targets[0] if isinstance(node, ast.Assign) else getattr(node, "target", None)
        if not isinstance(node, (ast.Assign, ast.AnnAssign)) or not isinstance(target, ast.Name):
            continue
        try:
            literals[target.id] = ast.literal_eval(node.value)
        except (ValueError, TypeError, SyntaxError, MemoryError, RecursionError):
            literals.pop(target.id, None)  # assigned something else last
    for name, value in literals.items():
        try:
            if name in namespace and not bool(namespace[name] == value):
                return True
        except Exception:  # a value that does not compare as a plain one
            return True
    return False


def _distribution_version(name: str) -> str | None:
    """`dist==version` of the installed distribution of top-level package `name`, None where
    there is none by that name or it is an editable install (its source can change unseen)."""
    try:
        distribution = importlib.metadata.distribution(name)
        direct = json.loads(distribution.read_text("direct_url.json") or "{}")
    except (importlib.metadata.PackageNotFoundError, ValueError):
        return None
    if isinstance(direct, dict) and (direct.get("dir_info") or {}).get("editable"):
        return None
    return f"{distribution.metadata['Name']}=={distribution.version}"


def _imports(module, own: str, seen: set) -> list[str]:
    """What `module` imports, outside the standard library, the versioned packages and its own
    package `own`: each by its distribution's version, else by its source (`_user_module`)."""
    names = set()
    for value in vars(module).values():
        if isinstance(value, types.ModuleType):
            names.add(value.__name__.split(".")[0])
        elif isinstance(value, type) or callable(value):
            names.add((getattr(value, "__module__", None) or "").split(".")[0])
    out = []
    for name in sorted(names - {"", own, "__main__"}):
        if name in sys.stdlib_module_names or name in sys.builtin_module_names:
            continue  # Python's own version is part of every key
        if name in _TRUSTED_MODULES:
            continue
        version = _distribution_version(name)
        out.append(f"{name}={version or _user_module(name, name, seen)}")
    return out


def _user_module(name: str, what: str, seen: set | None = None) -> str:
    """The description of module `name` (from outside the versioned packages): a digest of
    its source (its package's every file, `_package_files`, as they are now), its file's path
    in its package and what it imports (`_imports`), never its name (which the config loader
    may choose). Raises `_NotDescribable` for a module without a source file and for one that
    does not run what its file says (`_stale`: edited after it was imported, or its constants
    changed since)."""
    module = sys.modules.get(name)
    if module is None or not getattr(module, "__file__", None):
        raise _NotDescribable(f"{what} (its module has no source file)")
    seen = set() if seen is None else seen
    if name in seen:
        return "cycle"
    seen.add(name)
    root, files = _package_files(module)
    file = Path(module.__file__).resolve()
    digest = hashlib.sha256()
    try:
        for path in files:
            source = path.read_bytes()
            digest.update(f"{path.relative_to(root)}\n{len(source)}\n".encode())
            digest.update(source)
            if path == file and file.suffix == ".py" and _stale(module, source, file):
                raise _NotDescribable(f"{what} (it does not run what its source file says)")
    except (OSError, SyntaxError, ValueError) as error:
        raise _NotDescribable(f"{what} (its source: {type(error).__name__})") from None
    for line in _imports(module, module.__name__.split(".")[0], seen):
        digest.update(f"import {line}\n".encode())
    location = "" if len(files) == 1 else str(file.relative_to(root))
    token = f"{digest.hexdigest()}/{location}"
    _USER_MODULES[token] = module
    return token


def describe(obj) -> str:
    """A deterministic description of `obj` for the cache key: arrays by shape, dtype and
    weak type, everything else by value. Raises `_NotDescribable` for what it cannot
    describe faithfully."""
    if obj is None or isinstance(obj, (bool, int, float, complex, str, bytes)):
        return f"{type(obj).__name__}:{obj!r}"
    if eqx.is_array(obj):
        weak = getattr(obj, "weak_type", False)
        return f"array{tuple(obj.shape)}:{np.dtype(obj.dtype).str}:{int(bool(weak))}"
    if isinstance(obj, np.dtype):
        return f"dtype:{obj.str}"
    if isinstance(obj, enum.Enum):
        return f"{_qualified_name(type(obj))}.{obj.name}"
    if isinstance(obj, (tuple, list)):
        inner = ",".join(describe(x) for x in obj)
        return f"{_qualified_name(type(obj))}({inner})"
    if isinstance(obj, dict):
        items = sorted((describe(k), describe(v)) for k, v in obj.items())
        return "dict(" + ",".join(f"{k}:{v}" for k, v in items) + ")"
    if isinstance(obj, type):
        return f"class:{_qualified_name(obj)}"
    if dataclasses.is_dataclass(obj):
        fields = ",".join(
            f"{f.name}={describe(getattr(obj, f.name, None))}" for f in dataclasses.fields(obj)
        )
        return f"{_qualified_name(type(obj))}({fields})"
    if isinstance(obj, (types.FunctionType, types.BuiltinFunctionType, np.ufunc)) or (
        callable(obj) and hasattr(obj, "__wrapped__")  # jax.jit, jax.custom_jvp, ...
    ):
        inner = inspect.unwrap(obj)
        if getattr(inner, "__closure__", None):
            raise _NotDescribable(f"closure {getattr(inner, '__qualname__', inner)!r}")
        return f"function:{_qualified_name(obj)}"
    raise _NotDescribable(type(obj).__qualname__)


@functools.cache
def _source_digest() -> str:
    digest = hashlib.sha256()
    for path in sorted(_PACKAGE.rglob("*.py")):
        digest.update(str(path.relative_to(_PACKAGE)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def _environment() -> str:
    import equinox._errors

    versions = []
    for name in _VERSIONED:
        try:
            versions.append(f"{name}={importlib.metadata.version(name)}")
        except importlib.metadata.PackageNotFoundError:
            versions.append(f"{name}=absent")
    settings = sorted(
        f"{name}={value!r}"
        for name, value in jax.config.values.items()
        if "compilation_cache" not in name and "persistent_cache" not in name
    )
    device = jax.devices()[0]
    return "\n".join(
        [
            _FORMAT,
            _source_digest(),
            f"python={sys.version}",
            *versions,
            *settings,
            f"device={device.platform}:{device.device_kind}:{jax.device_count()}",
            f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')}",
            f"EQX_ON_ERROR={equinox._errors.EQX_ON_ERROR}",
        ]
    )


def cache_key(function: Callable, args: tuple) -> str:
    """The key of `function(*args)`; raises `_NotDescribable` if there is none."""
    text = "\n".join([_environment(), describe(function), describe(args)])
    return hashlib.sha256(text.encode()).hexdigest()


def directory_problem(directory: Path) -> str | None:
    """What makes `directory` unfit to hold code that this process runs: not a directory,
    owned by another user, or writable by its group or others; None if it is private or
    does not exist."""
    try:
        info = os.stat(directory)
    except (FileNotFoundError, NotADirectoryError):  # absent: created private when written
        return None
    if not stat.S_ISDIR(info.st_mode):
        return "not a directory"
    if info.st_uid != os.geteuid():
        return f"owned by uid {info.st_uid}, not by this user (uid {os.geteuid()})"
    mode = f"mode {stat.S_IMODE(info.st_mode):04o}"
    if info.st_mode & stat.S_IWOTH:
        return f"writable by others ({mode})"
    if info.st_mode & stat.S_IWGRP:
        return f"writable by its group ({mode})"
    return None


# The builtin classes a tree structure may name. `NoneType` is not an attribute of
# `builtins`, and no other builtin is looked up by name.
_BUILTIN_CLASSES = {
    cls.__name__: cls for cls in (tuple, list, dict, type(None), bool, int, float, complex, str)
}


def _class_name(cls: type) -> str:
    if cls.__module__ == "builtins":
        if _BUILTIN_CLASSES.get(cls.__name__) is not cls:
            raise _NotDescribable(f"builtins.{cls.__name__}")
        return f"builtins:{cls.__name__}"
    name = _qualified_name(cls)  # raises for a class it cannot describe
    return name if name.startswith("user:") else f"{cls.__module__}:{cls.__qualname__}"


def _find_class(name: str) -> type:
    """The class that `name` (`module:qualname`) names in an already imported module of this
    package or a versioned one, or one of `_BUILTIN_CLASSES`, or (`user:<source>:<qualname>`)
    in a module this process has described by its source (`_user_module`): one the config
    or the caller imported, whose source the key holds. Nothing is imported. Raises
    `ValueError` for anything else."""
    module, _, qualname = name.partition(":")
    if module == "builtins":
        found = _BUILTIN_CLASSES.get(qualname)
    elif module == "user":
        token, _, qualname = qualname.rpartition(":")
        found = _attribute_path(_USER_MODULES[token], qualname) if token in _USER_MODULES else None
    elif module.split(".")[0] in _TRUSTED_MODULES and module in sys.modules:
        found = _attribute_path(sys.modules[module], qualname)
    else:
        found = None
    if not isinstance(found, type):
        raise ValueError(f"{name!r} is not a class of an imported module of the allowed packages")
    return found


def _missing():
    from equinox._module._flatten import MISSING

    return MISSING


def _encode_value(value):
    """Auxiliary data as JSON: plain scalars as themselves, everything else tagged."""
    if value is _missing():
        # Equinox marks absent wrapper fields with a singleton, compared by identity.
        return {"missing": True}
    if value is None or type(value) in (bool, int, float, str):
        return value
    if type(value) in (tuple, list):
        return {type(value).__name__: [_encode_value(item) for item in value]}
    if type(value) is dict:
        return {"dict": [[_encode_value(k), _encode_value(v)] for k, v in value.items()]}
    if isinstance(value, type):
        return {"class": _class_name(value)}
    if isinstance(value, enum.Enum):
        return {"enum": _class_name(type(value)), "name": value.name}
    if type(value) is np.dtype:
        return {"dtype": value.str}
    raise _NotDescribable(f"{type(value).__qualname__} in the output's tree structure")


def _decode_value(data):
    if data is None or type(data) in (bool, int, float, str):
        return data
    # A tagged value is an object of one key (an enumeration member's, of two).
    if type(data) is not dict or len(data) != 1 + ("enum" in data):
        raise ValueError(f"unexpected {type(data).__name__} in the tree structure")
    if data.get("missing") is True:
        return _missing()
    if type(data.get("tuple")) is list:
        return tuple(_decode_value(item) for item in data["tuple"])
    if type(data.get("list")) is list:
        return [_decode_value(item) for item in data["list"]]
    if type(data.get("dict")) is list:
        return {_decode_value(k): _decode_value(v) for k, v in data["dict"]}
    if type(data.get("class")) is str:
        return _find_class(data["class"])
    if type(data.get("enum")) is str and type(data.get("name")) is str:
        cls = _find_class(data["enum"])
        if not issubclass(cls, enum.Enum):
            raise ValueError(f"{data['enum']!r} is not an enumeration")
        return cls[data["name"]]
    if type(data.get("dtype")) is str:
        return np.dtype(data["dtype"])
    raise ValueError(f"unexpected entry {sorted(data)} in the tree structure")


def _encode_tree(treedef) -> dict | str:
    node = treedef.node_data()
    if node is None:
        return "*"
    cls, aux = node
    return {
        "class": _class_name(cls),
        "aux": _encode_value(aux),
        "children": [_encode_tree(child) for child in treedef.children()],
    }


def _decode_tree(data):
    if data == "*":
        return jtu.tree_structure(0)
    if type(data) is not dict or set(data) != {"class", "aux", "children"}:
        raise ValueError("a tree node is not of the stored form")
    children = [_decode_tree(child) for child in data["children"]]
    node = (_find_class(data["class"]), _decode_value(data["aux"]))
    # Fails for a class that is not a registered pytree node.
    return jtu.PyTreeDef.from_node_data_and_children(jtu.default_registry, node, children)


def _dump_tree(treedef) -> bytes:
    """The tree structure as one line of JSON; raises `_NotDescribable` where the JSON would
    not give back the same structure."""
    text = json.dumps(_encode_tree(treedef), separators=(",", ":"))
    if _decode_tree(json.loads(text)) != treedef:
        raise _NotDescribable("the output's tree structure (it does not survive JSON)")
    return text.encode()


# An entry: one header line with the format and the sha256 of the rest, one line of the
# output's tree structure as JSON, then the serialized `Exported`.
def _entry(tree: bytes, serialized: bytes) -> bytes:
    body = tree + b"\n" + serialized
    return f"{_FORMAT} sha256={hashlib.sha256(body).hexdigest()}\n".encode() + body


class _Rejected(Exception):
    """A stored entry that is not used."""


# Far beyond any traced solve's entry (a few MB): a larger file is not read.
_MAX_ENTRY_BYTES = 2**30


def _read_entry(path: Path):
    try:  # a regular file only: a FIFO planted as an entry would block the read forever
        data = read_regular_file(path, _MAX_ENTRY_BYTES)
    except NotARegularFile as error:
        raise _Rejected(str(error)) from None
    header, _, body = data.partition(b"\n")
    prefix = f"{_FORMAT} sha256=".encode()
    if not header.startswith(prefix):
        raise _Rejected(f"not a {_FORMAT} entry")
    if header[len(prefix) :] != hashlib.sha256(body).hexdigest().encode():
        raise _Rejected("its contents do not match the sha256 recorded when it was written")
    tree, _, serialized = body.partition(b"\n")
    out_tree = _decode_tree(json.loads(tree))
    exported = jax.export.deserialize(bytearray(serialized))
    if out_tree.num_leaves != len(exported.out_avals):
        raise _Rejected("its tree structure does not fit its function's outputs")
    return exported, out_tree


def _write_entry(path: Path, data: bytes) -> None:
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    # A name of its own per writer: processes storing the same key at once each rename a
    # whole file into place.
    fd, partial = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".partial", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as file:
            file.write(data)
            file.flush()
            os.fsync(file.fileno())
        os.replace(partial, path)
    except BaseException:
        Path(partial).unlink(missing_ok=True)
        raise


def _compiled_export(exported, out_tree, leaves, status: str, what: str) -> PreparedCall:
    phases.enter("compiling", what)
    compiled = jax.jit(exported.call).lower(*leaves).compile()

    def run(*args):
        dynamic = eqx.filter(args, eqx.is_array)
        return jax.tree.unflatten(out_tree, compiled(*jax.tree.leaves(dynamic)))

    return PreparedCall(run, status, compiled)


def _first_line(error: BaseException) -> str:
    return (str(error).splitlines() or [""])[0][:200]


def _set_aside(path: Path, reason: str) -> None:
    print(f"warning: cache entry {path} not used ({reason}); tracing afresh", file=sys.stderr)
    path.unlink(missing_ok=True)


# Per process: the exported function of each key (traced once, whichever thread gets there
# first), and its executable for each placement of the arguments (one per device).
_EXPORTED: dict[str, tuple] = {}
_PREPARED: dict[tuple, PreparedCall] = {}
_KEY_LOCKS: dict[str, threading.Lock] = {}
_LOCKS_LOCK = threading.Lock()


def _key_lock(key: str) -> threading.Lock:
    with _LOCKS_LOCK:
        return _KEY_LOCKS.setdefault(key, threading.Lock())


def _placement(leaves) -> tuple:
    """The devices the committed array leaves are on (the rest go where JAX puts them)."""
    devices = set()
    for leaf in leaves:
        if isinstance(leaf, jax.Array) and leaf.committed:
            devices.update(d.id for d in leaf.devices())
    return tuple(sorted(devices))


def _exported(function, key: str, path: Path, leaves, in_tree, static, what: str):
    """`(exported, out_tree, status)` of `key`: read from `path`, else traced, exported and
    written there; raises `_NotDescribable` or `_Uncached` where it cannot be exported."""
    if path.exists():
        phases.enter("reading", f"{what} from the cache" if what else "the cache")
        try:
            exported, out_tree = _read_entry(path)
            return exported, out_tree, "hit"
        # A damaged or foreign entry: traced afresh below, and replaced.
        except _Rejected as error:
            _set_aside(path, str(error))
        except Exception as error:
            _set_aside(path, f"{type(error).__name__}: {_first_line(error)}")

    out_trees = []

    def flat_function(*leaves):
        output = function(*eqx.combine(jax.tree.unflatten(in_tree, leaves), static))
        out_leaves, out_tree = jax.tree.flatten(output)
        out_trees.append(out_tree)
        return out_leaves

    phases.enter("tracing", what)  # and lowering: JAX's durations tell them apart
    try:
        serialized = jax.export.export(jax.jit(flat_function))(*leaves).serialize()
        # Run what a later process will load (serializing drops the outputs' weak types,
        # which are part of the next call's key), and check that it loads.
        exported = jax.export.deserialize(serialized)
        out_tree = out_trees[-1]
        data = _entry(_dump_tree(out_tree), bytes(serialized))
    except _NotDescribable:
        raise
    except Exception as error:
        raise _Uncached(f"{type(error).__name__}: {_first_line(error)}") from None
    status = "stored"
    try:
        _write_entry(path, data)
    except OSError as error:  # an unwritable cache costs the next process a trace, no more
        status = f"uncached: cannot write {path.parent}: {error.strerror or error}"
    return exported, out_tree, status


_DIRECTORY: list[Path | None] = [None]


def set_directory(directory: Path | None) -> None:
    """The directory this process keeps its traced functions in (None: not kept), and the
    engine's compiled calls routed through it (`robust_adp.engine.set_compiler`).
    `configure(cache=...)` sets it to `cache/exported`."""
    _DIRECTORY[0] = None if directory is None else Path(directory)
    set_compiler(None if directory is None else _cached)


def _cached(function: Callable, *args, eager: bool = False, what: str = "") -> PreparedCall:
    return prepare(function, *args, directory=_DIRECTORY[0], eager=eager, what=what)


def configured_directory() -> Path | None:
    """The directory `set_directory` gave, None if none."""
    return _DIRECTORY[0]


class _Uncached(Exception):
    """A function that cannot be exported (host callbacks, ...)."""


def prepare(
    function: Callable, *args, directory: Path | None, eager: bool = False, what: str = ""
) -> PreparedCall:
    """`function` compiled for `args` as by `eqx.filter_jit` (arrays traced, everything
    else static): loaded from `directory` if it is there, else traced, compiled and stored
    there. Without a directory, or where the cache cannot be used, `eqx.filter_jit`'s own
    (in-memory, compiled on first call, or here with `eager`). Every output leaf must be an
    array.

    Thread-safe: threads preparing the same call at once trace it once, then each compiles it
    for the devices its arguments are on (committed arrays), so one stored entry serves
    every device. Reading, tracing and compiling are announced as phases (`robust_adp.phases`) of
    `what` (`the solve`, say)."""

    def traced(status: str) -> PreparedCall:
        return jit_call(function, status, args if eager else None, what)

    if directory is None:
        return traced("off")
    problem = directory_problem(Path(directory))
    if problem is not None:
        return traced(f"uncached: {directory}: {problem}")
    try:
        key = cache_key(function, args)
    except _NotDescribable as error:
        return traced(f"uncached: cannot describe {error}")
    dynamic, static = eqx.partition(args, eqx.is_array)
    leaves, in_tree = jax.tree.flatten(dynamic)
    placement = (key, _placement(leaves))
    with _key_lock(key):
        if placement in _PREPARED:
            return _PREPARED[placement]
        if key not in _EXPORTED:
            path = Path(directory) / f"{key}.jaxexport"
            try:
                _EXPORTED[key] = _exported(function, key, path, leaves, in_tree, static, what)
            except _NotDescribable as error:
                return traced(f"uncached: cannot describe {error}")
            except _Uncached as error:
                return traced(f"uncached: {error}")
        exported, out_tree, status = _EXPORTED[key]
    prepared = _compiled_export(exported, out_tree, leaves, status, what)
    with _key_lock(key):
        return _PREPARED.setdefault(placement, prepared)
