"""Compiled calls: how the engine's batches and the tuning's loss and gradient are compiled.

Each goes through `compile_call`, which traces and compiles as `eqx.filter_jit` does (arrays
traced, everything else static), or, where an application has installed a compiler of its own
(`set_compiler`; `robust_adp.app.use_cache` installs one that keeps traced functions on disk),
through that."""

import functools
from collections.abc import Callable

import equinox as eqx
import jax

from .. import phases


class PreparedCall:
    """A function compiled for its arguments' structure, ready to run: call it with
    arguments of that structure. `status` says how it was prepared: `hit` (loaded, not
    traced), `stored` (traced, exported and written), `uncached: <reason>` (traced as by
    `eqx.filter_jit`) or `off` (no cache)."""

    def __init__(self, run: Callable, status: str, compiled=None):
        self._run = run
        self.status = status
        # The `jax.stages.Compiled` once compiled (its memory analysis), else None.
        self.compiled = compiled

    def __call__(self, *args):
        return self._run(*args)


@functools.cache
def _filter_jit(function: Callable) -> Callable:
    return eqx.filter_jit(function)


def jit_call(
    function: Callable, status: str, args: tuple | None = None, what: str = ""
) -> PreparedCall:
    """`function` as by `eqx.filter_jit`: compiled on the first call and kept in memory, or at
    once for `args` where given (tracing and compiling announced as phases of `what`,
    `robust_adp.phases`)."""
    if args is None:
        return PreparedCall(_filter_jit(function), status)
    # A jit of its own, so the executable lives as long as the returned call: equinox's
    # wrappers share one jit per function name, whose caches keep every executable (each
    # holds its own mapped code, and a long process of tunings ran out of mappings).
    dynamic, static = eqx.partition(args, eqx.is_array)
    phases.enter("tracing", what)
    traced = jax.jit(lambda dynamic: function(*eqx.combine(dynamic, static))).trace(dynamic)
    phases.enter("lowering", what, shown=False)
    lowered = traced.lower()
    phases.enter("compiling", what)
    compiled = lowered.compile()

    def run(*args):
        return compiled(eqx.filter(args, eqx.is_array))

    return PreparedCall(run, status, compiled)


# The compiler `set_compiler` installed for this process, None for `jit_call`'s.
_COMPILER: list[Callable | None] = [None]


def set_compiler(compiler: Callable | None) -> None:
    """Route this process's `compile_call`s through `compiler(function, *args, eager=...,
    what=...) -> PreparedCall` (None: back to `jit_call`)."""
    _COMPILER[0] = compiler


def compile_call(function: Callable, *args, eager: bool = False, what: str = "") -> PreparedCall:
    """`function` compiled for `args` (every output leaf an array): by the compiler
    `set_compiler` installed, else as by `eqx.filter_jit` (in memory; compiled on the first
    call, or here with `eager`)."""
    compiler = _COMPILER[0]
    if compiler is None:
        return jit_call(function, "off", args if eager else None, what)
    return compiler(function, *args, eager=eager, what=what)
