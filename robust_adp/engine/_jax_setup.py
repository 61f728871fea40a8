"""How a process that runs the package's solves sets JAX up: float64, the number of host
CPU devices, Equinox's runtime checks, the persistent compilation cache. The command line
does it for itself, and a Dask worker plugin for every worker."""

import contextlib
import os
import re
import sys
from pathlib import Path

_DEVICE_FLAG = re.compile(r"--xla_force_host_platform_device_count=\d+")


def with_cpu_devices(flags: str, count: int) -> str:
    """`flags` (an `XLA_FLAGS` value) splitting the host into `count` CPU devices."""
    flag = f"--xla_force_host_platform_device_count={count}"
    return (
        _DEVICE_FLAG.sub(flag, flags) if _DEVICE_FLAG.search(flags) else f"{flags} {flag}"
    ).strip()


def configure_jax(cpu_devices=None, equinox_errors=None, cache=None) -> None:
    """Float64 on; with `cpu_devices`, that many host devices (if JAX has not started its CPU
    backend in this process yet); `equinox_errors` for Equinox's runtime checks (unless the
    environment sets `EQX_ON_ERROR`); `cache`, a directory for compiled executables, and
    under it `exported/` for the sweep's and tuning's traced functions (`_export_cache`)."""
    if cpu_devices is not None:
        os.environ["XLA_FLAGS"] = with_cpu_devices(os.environ.get("XLA_FLAGS", ""), cpu_devices)
    import jax

    jax.config.update("jax_enable_x64", True)
    if cache is not None:
        from ._export_cache import set_directory

        set_aside_irregular_entries(Path(cache))
        jax.config.update("jax_compilation_cache_dir", str(cache))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
        set_directory(Path(cache) / "exported")
    if equinox_errors is not None and "EQX_ON_ERROR" not in os.environ:
        with contextlib.suppress(ImportError, AttributeError):
            import equinox._errors

            equinox._errors.EQX_ON_ERROR = equinox_errors


# The names JAX's persistent cache gives its entries (`jax._src.lru_cache`).
_JAX_ENTRY_SUFFIXES = ("-cache", "-atime")


def set_aside_irregular_entries(cache: Path) -> None:
    """Remove the entries of JAX's compilation cache in `cache` that are not regular files.
    JAX reads an entry with a plain read: a FIFO there would block the process forever and a
    link to a device would feed it without end. One warning line each."""
    try:
        entries = list(os.scandir(cache))
    except OSError:
        return
    for entry in entries:
        if not entry.name.endswith(_JAX_ENTRY_SUFFIXES):
            continue
        try:  # a directory there fails JAX's read, which JAX reports and survives
            usable = entry.is_file() or entry.is_dir(follow_symlinks=False)
        except OSError:
            usable = False
        if not usable:
            print(
                f"warning: compilation cache entry {entry.path} not used (not a regular "
                "file); removed",
                file=sys.stderr,
            )
            with contextlib.suppress(OSError):
                os.unlink(entry.path)


def default_cache() -> str:
    """`ROBUST_ADP_CACHE`, else `~/.cache/robust-adp/jax` (the empty string: no cache)."""
    return os.environ.get("ROBUST_ADP_CACHE", str(Path.home() / ".cache" / "robust-adp" / "jax"))


def cache_problem(cache: Path) -> str | None:
    """Create `cache` (mode 0700) if missing; what makes it unfit to hold code this process
    runs (`_export_cache.directory_problem`), None if it is private."""
    from ._export_cache import directory_problem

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
    configure_jax(equinox_errors="nan", cache=cache)
    return cache
