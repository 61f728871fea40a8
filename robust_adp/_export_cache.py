"""A jit whose traced and lowered functions are kept on disk, so that a new process skips
tracing as JAX's persistent compilation cache lets it skip compiling.

JAX's persistent cache is keyed by the lowered program, so every process still traces and
lowers before it can look anything up: 1.6-2.1 s for one closed-loop solve, more than the
rest of a cached CLI start. Here the key is computed from what determines the trace instead:

- the arguments, walked field by field: the shape, dtype and weak type of every array, the
  value of everything else (`eqx.filter_jit`'s split between traced and static);
- the source of this package (a digest of every `.py` file in it) and the versions of the
  packages that trace it (JAX, diffrax, equinox, ...);
- every JAX configuration value but the cache's own, the device kind and count, `XLA_FLAGS`,
  and equinox's error mode.

A stored function is a `jax.export.Exported` of the flattened call, with the output's tree
structure. Anything the key cannot describe faithfully (a function or class from outside
the versioned packages, whose source could change unseen; an object without a value repr)
is not cached: the call is traced as usual. So is a function that cannot be exported (host
callbacks: a progress bar, equinox's checks in their default `raise` mode).

Like JAX's persistent cache beside it, whose entries are machine code, the directory must be
trusted: loading an entry unpickles its tree structure.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
import hashlib
import importlib.metadata
import inspect
import io
import os
import pickle
import types
from collections.abc import Callable
from pathlib import Path

import equinox as eqx
import jax
import numpy as np

_FORMAT = "robust-adp-export-1"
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
_PACKAGE = Path(__file__).resolve().parent
_TRUSTED_MODULES = ("robust_adp", "builtins", *_VERSIONED)


class _NotDescribable(Exception):
    """An argument the cache key cannot describe."""


def _qualified_name(obj) -> str:
    module = getattr(obj, "__module__", None) or ""
    qualname = getattr(obj, "__qualname__", None) or ""
    if not qualname or "<" in qualname or module.split(".")[0] not in _TRUSTED_MODULES:
        raise _NotDescribable(f"{module}.{qualname or type(obj).__name__}")
    return f"{module}.{qualname}"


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


class _TreePickler(pickle.Pickler):
    # Equinox marks absent wrapper fields in a module's tree structure with a singleton,
    # compared by identity: it must come back as that same object.
    def persistent_id(self, obj):
        from equinox._module._flatten import MISSING

        return "equinox.MISSING" if obj is MISSING else None


class _TreeUnpickler(pickle.Unpickler):
    def persistent_load(self, pid):
        from equinox._module._flatten import MISSING

        if pid != "equinox.MISSING":
            raise pickle.UnpicklingError(f"unknown persistent id {pid!r}")
        return MISSING


def _dump_tree(treedef) -> bytes:
    buffer = io.BytesIO()
    _TreePickler(buffer).dump(treedef)
    return buffer.getvalue()


def _load_tree(data: bytes):
    return _TreeUnpickler(io.BytesIO(data)).load()


class PreparedCall:
    """A function compiled for its arguments' structure, ready to run: call it with
    arguments of that structure. `status` says how it was prepared: `hit` (loaded, not
    traced), `stored` (traced, exported and written), `uncached: <reason>` (traced as by
    `eqx.filter_jit`) or `off` (no directory given)."""

    def __init__(self, run: Callable, status: str):
        self._run = run
        self.status = status

    def __call__(self, *args):
        return self._run(*args)


@functools.cache
def _filter_jit(function: Callable) -> Callable:
    return eqx.filter_jit(function)


def _traced(function: Callable, status: str) -> PreparedCall:
    # Compiled on the first call and kept in memory, as by `eqx.filter_jit`.
    return PreparedCall(_filter_jit(function), status)


def _compiled_export(exported, out_tree, leaves, status: str) -> PreparedCall:
    compiled = jax.jit(exported.call).lower(*leaves).compile()

    def run(*args):
        dynamic = eqx.filter(args, eqx.is_array)
        return jax.tree.unflatten(out_tree, compiled(*jax.tree.leaves(dynamic)))

    return PreparedCall(run, status)


_PREPARED: dict[str, PreparedCall] = {}


def prepare(function: Callable, *args, directory: Path | None) -> PreparedCall:
    """`function` compiled for `args` as by `eqx.filter_jit` (arrays traced, everything
    else static): loaded from `directory` if it is there, else traced, compiled and stored
    there. Without a directory, or where the cache cannot be used, `eqx.filter_jit`'s own
    (in-memory, compiled on first call). Every output leaf must be an array."""
    if directory is None:
        return _traced(function, "off")
    try:
        key = cache_key(function, args)
    except _NotDescribable as error:
        return _traced(function, f"uncached: cannot describe {error}")
    if key in _PREPARED:
        return _PREPARED[key]
    path = Path(directory) / f"{key}.jaxexport"
    dynamic, static = eqx.partition(args, eqx.is_array)
    leaves, in_tree = jax.tree.flatten(dynamic)
    if path.exists():
        try:
            with np.load(path) as stored:
                exported = jax.export.deserialize(bytearray(stored["exported"].tobytes()))
                out_tree = _load_tree(stored["out_tree"].tobytes())
            prepared = _compiled_export(exported, out_tree, leaves, "hit")
            _PREPARED[key] = prepared
            return prepared
        except Exception:  # a damaged or foreign file: trace afresh and replace it
            path.unlink(missing_ok=True)

    out_trees = []

    def flat_function(*leaves):
        output = function(*eqx.combine(jax.tree.unflatten(in_tree, leaves), static))
        out_leaves, out_tree = jax.tree.flatten(output)
        out_trees.append(out_tree)
        return out_leaves

    try:
        serialized = jax.export.export(jax.jit(flat_function))(*leaves).serialize()
        # Run what a later process will load (serializing drops the outputs' weak types,
        # which are part of the next call's key), and check that it loads.
        exported = jax.export.deserialize(serialized)
        out_tree = out_trees[-1]
        tree_bytes = _dump_tree(out_tree)
        if _load_tree(tree_bytes) != out_tree:
            raise ValueError("the output's tree structure does not survive pickling")
    except Exception as error:
        reason = f"uncached: {type(error).__name__}: {str(error).splitlines()[0][:200]}"
        return _traced(function, reason)
    prepared = _compiled_export(exported, out_tree, leaves, "stored")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_suffix(f".partial{os.getpid()}")
        with open(partial, "wb") as file:
            np.savez(
                file,
                exported=np.frombuffer(bytes(serialized), np.uint8),
                out_tree=np.frombuffer(tree_bytes, np.uint8),
            )
        partial.replace(path)
    except OSError as error:  # an unwritable cache costs the next process a trace, no more
        prepared.status = f"uncached: cannot write {directory}: {error.strerror or error}"
    _PREPARED[key] = prepared
    return prepared
