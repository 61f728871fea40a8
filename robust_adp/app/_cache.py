"""The application's caches: JAX's compiled executables and the traced functions of runs,
sweeps and tunings (`_export_cache`), both in one private directory (`ROBUST_ADP_CACHE`, else
`~/.cache/robust-adp/jax`)."""

import os
from pathlib import Path

from ..engine import configure_jax
from ._export_cache import directory_problem, set_directory


def configure(cpu_devices=None, equinox_errors=None, cache=None) -> None:
    """`robust_adp.engine.configure_jax(cpu_devices, equinox_errors, cache)`, and with
    `cache` the traced functions kept under it in `exported/`, so that the engine's compiled
    calls (`robust_adp.engine.compile_call`) are loaded from there when a later process
    needs them again."""
    configure_jax(cpu_devices=cpu_devices, equinox_errors=equinox_errors, cache=cache)
    if cache is not None:
        set_directory(Path(cache) / "exported")


def default_cache() -> str:
    """`ROBUST_ADP_CACHE`, else `~/.cache/robust-adp/jax` (the empty string: no cache)."""
    return os.environ.get("ROBUST_ADP_CACHE", str(Path.home() / ".cache" / "robust-adp" / "jax"))


def cache_problem(cache: Path) -> str | None:
    """Create `cache` (mode 0700) if missing; what makes it unfit to hold code this process
    runs (`directory_problem`), None if it is private."""
    try:
        cache.mkdir(mode=0o700, parents=True, exist_ok=True)
        return directory_problem(cache)
    except FileExistsError:
        return "not a directory"
    except OSError as error:
        return f"cannot create it: {error.strerror or error}"


def use_cache(directory: str | Path | None = None) -> Path:
    """Keep compiled executables and the traced functions of `sweep`, `tune` and the command
    line's runs in `directory` (default: `ROBUST_ADP_CACHE`, else `~/.cache/robust-adp/jax`),
    as the command line does, so that a later process neither traces nor compiles what an
    earlier one ran with the same structure. Returns the directory.

    Also turns on float64 and turns Equinox's runtime checks into NaNs (unless
    `EQX_ON_ERROR` is set): a failed check then shows up as a non-finite result and its
    `status`, and the executables hold no host callback, which could not be kept. Call it
    first, before anything is traced. Both caches hold code that is run as it is read: a
    directory owned by another user or writable by its group or others is refused
    (`ValueError`, one line)."""
    text = default_cache() if directory is None else str(directory)
    if not text:
        raise ValueError("directory: give a directory (ROBUST_ADP_CACHE is empty)")
    cache = Path(text)
    problem = cache_problem(cache)
    if problem is not None:
        raise ValueError(f"cache directory {cache}: {problem}; make it a private directory")
    configure(equinox_errors="nan", cache=cache)
    return cache
