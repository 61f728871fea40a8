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
    environment sets `EQX_ON_ERROR`); `cache`, a directory for JAX's compiled executables
    (`robust_adp.app.configure` also keeps the traced functions under it)."""
    if cpu_devices is not None:
        os.environ["XLA_FLAGS"] = with_cpu_devices(os.environ.get("XLA_FLAGS", ""), cpu_devices)
    import jax

    jax.config.update("jax_enable_x64", True)
    if cache is not None:
        set_aside_irregular_entries(Path(cache))
        jax.config.update("jax_compilation_cache_dir", str(cache))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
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
