"""`python -m robust_adp`: the working directory off the import path, as for `robust-adp`.

Python puts the working directory first on `sys.path` for `python -m`, so a file there named
like a module (`click.py`, `numpy.py`) would be imported in place of the installed one. The
console script and the sweep's restarted interpreter (`python -P`) never have it there. This
runs first in the package, before any dependency is imported; a package `./robust_adp/` in the
working directory is what Python itself runs instead of this one, which only `python -P -m
robust_adp` or the console script avoid.
"""

import os
import sys


def _module_run_as_main() -> str | None:
    """The module that `-m` names on the interpreter's command line, None if none."""
    args = iter(sys.orig_argv[1:])
    for arg in args:
        if not arg.startswith("-") or arg in ("-", "--") or arg.startswith("--"):
            return None  # a script, stdin, or the end of the options: no -m
        flags = arg[1:]
        for k, flag in enumerate(flags):
            if flag == "m":
                return flags[k + 1 :] or next(args, None)
            if flag == "c":
                return None
            if flag in "WX":  # their value is the rest of the word or the next argument
                if k == len(flags) - 1:
                    next(args, None)
                break
    return None


def drop_working_directory() -> None:
    """Remove the working directory that `python -m robust_adp[.module]` put first on
    `sys.path` (nothing otherwise, or under `python -P`)."""
    module = _module_run_as_main()
    if module is None or sys.flags.safe_path:
        return
    if module != "robust_adp" and not module.startswith("robust_adp."):
        return
    if sys.path and sys.path[0] in ("", os.getcwd()):
        del sys.path[0]


drop_working_directory()
