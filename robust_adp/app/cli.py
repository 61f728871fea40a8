"""The `robust-adp` command line: run one config, reproduce the thesis, compare configs."""

import contextlib
import os
import re
import signal
import sys
import threading
from pathlib import Path

import click

from ..engine import configure_jax, with_cpu_devices
from ._cache import cache_problem, configure, default_cache


def _setup_jax() -> Path | None:
    """float64, and the compilation caches under `ROBUST_ADP_CACHE`; returns the directory
    of the traced solves (`_export_cache`), None if caching is off. Both caches hold code
    that is run as it is read, so the directory must be private: one owned by another user
    or writable by its group or others is refused (exit status 2)."""
    configure_jax()
    cache = default_cache()
    if not cache:
        return None
    problem = cache_problem(Path(cache))
    if problem is not None:
        _fail(
            f"ROBUST_ADP_CACHE {cache}: {problem}; make it a private directory of your own "
            '(chmod 700) or set ROBUST_ADP_CACHE="" to turn caching off'
        )
    # Equinox's runtime checks compile to host callbacks by default, and JAX's persistent
    # cache refuses executables with host callbacks; as NaNs instead, a failed check shows
    # up as a non-finite result (reported in `status`) and the executable can be cached.
    configure(equinox_errors="nan", cache=cache)
    return Path(cache) / "exported"


# An --out path: what it must be (a directory, or one that can be made) is checked by
# `_check_out`, which says it in one line, rather than by click (a usage message).
_OUT = click.Path()

_figure_format_option = click.option(
    "--figure-format",
    type=click.Choice(["png", "pdf", "svg"]),
    default="png",
    show_default=True,
    help="File format of the figures.",
)

_progress_option = click.option(
    "--progress",
    is_flag=True,
    help="Show the solver's progress bar. Its host callback keeps the executable out of "
    "JAX's compilation cache, so the run compiles afresh each time.",
)


# C0 and C1 control characters but tab and newline, and DEL: printed as they are, a config's
# description or a path could move the cursor or retitle the terminal (an OSC sequence).
_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f-\x9f]")


def _printable(text: str) -> str:
    """`text` with its control characters (`_CONTROL`) written as escapes (`\\x1b`)."""
    return _CONTROL.sub(lambda match: f"\\x{ord(match[0]):02x}", str(text))


def _echo(message: str, err: bool = False) -> None:
    click.echo(_printable(message), err=err)
    (sys.stderr if err else sys.stdout).flush()


def _fail(message: str) -> None:
    _echo(f"error: {message}", err=True)
    sys.exit(2)


def _where(out: Path, option: str | None) -> str:
    return f"{option} {out}" if option else f"{out}"


def _check_out(
    out: Path, *, inside: bool = True, file: bool = False, option: str | None = "--out"
) -> None:
    """Exit 2 with one line unless `out` can be created and written (`_atomic.unwritable`):
    checked before any work, so that a run does not fail at its end. `option`: the argument
    `out` was given as, for the message (None: a positional argument)."""
    from ._atomic import unwritable

    reason = unwritable(out, inside=inside, file=file)
    if reason is not None:
        _fail(f"{_where(out, option)}: {reason}")


def _kept(kept) -> str:
    return kept() if callable(kept) else kept


@contextlib.contextmanager
def _writing(
    out: Path, kept, *, inside: bool = True, file: bool = False, option: str | None = "--out"
):
    """Check `out`, hold its `OutputLock` for the block, and turn Ctrl-C into exit status 130
    after one line saying what is kept: what the interrupted step says
    (`_atomic.Interrupted`), else `kept` (a string, or a function giving it at that moment);
    a write the disk refuses (`_atomic.WriteFailed`, or an `OSError` of
    `_atomic.DISK_ERRORS`) into exit status 2 after one line saying which and what is kept.
    `inside`: the command writes into `out` (not only beside it); `file`: `out` is a file;
    `option`: as for `_check_out`."""
    from ._atomic import Interrupted, OutputLock, OutputLocked, write_failure

    where = _where(out, option)
    lock = OutputLock(out)
    try:
        _check_out(out, inside=inside, file=file, option=option)
        try:
            lock.acquire()
        except OutputLocked as error:
            _fail(f"{where}: {error}")
        except OSError as error:
            failure = write_failure(error, lock.file)
            _fail(f"{where}: {failure or error.strerror or error}")
        yield
    except KeyboardInterrupt as error:
        if _Commands.exiting_at_once:
            # The process ends here: a second Ctrl-C must not cut the report short.
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        lock.release()
        said = str(error) if isinstance(error, Interrupted) else ""
        _echo(f"interrupted: {said or _kept(kept)}", err=True)
        sys.exit(130)
    except OSError as error:
        failure = write_failure(error, out)
        if failure is None:
            raise
        lock.release()
        _fail(f"{where}: {failure}; {failure.kept or _kept(kept)}")
    finally:
        lock.release()


def _refuse_replacing(out: Path, problem: str | None, option: str | None = "--out") -> None:
    if problem is not None:
        _fail(f"{_where(out, option)}: {problem}")


# The tables that only a sweep spec or a tuning spec has at its top level (both have `base`).
_SPEC_TABLES = {"sweep": ("axis", "monte_carlo"), "tune": ("param", "objective")}


def _not_a_config(path) -> str | None:
    """The one line for a sweep or tuning spec given where a config is expected (its
    top-level `base` and its axes or parameters say which); None for any other file."""
    from .config import load_toml

    try:
        table = load_toml(Path(path), ValueError, "config")
    except ValueError:
        return None
    if "base" not in table:
        return None
    for command, keys in _SPEC_TABLES.items():
        if any(key in table for key in keys):
            kind = "sweep" if command == "sweep" else "tuning"
            return (
                f"{path}: is a {kind} spec, not a config; run it with robust-adp {command} {path}"
            )
    return None


def _default_configs() -> Path:
    here = Path.cwd() / "configs"
    if here.is_dir():
        return here
    return Path(__file__).resolve().parents[2] / "configs"


def _redeliver_interrupt(unraisable) -> None:
    """Python drops a KeyboardInterrupt raised where it cannot propagate (a weakref callback,
    as importlib and JAX run), and the command would go on: send SIGINT again a moment later,
    from a thread, so that it reaches the command once the callback has returned."""
    if unraisable.exc_type is not None and issubclass(unraisable.exc_type, KeyboardInterrupt):
        again = threading.Timer(0.01, os.kill, (os.getpid(), signal.SIGINT))
        again.daemon = True
        again.start()
    else:
        sys.__unraisablehook__(unraisable)


class _Commands(click.Group):
    """The command group; from the command line (`args` None, not a test's `CliRunner`), an
    interrupted command's exit status 130 ends the process at once: the interpreter's
    teardown after a trace or compile cut short by Ctrl-C crashes in JAX (SIGSEGV), which
    would replace the status."""

    exiting_at_once = False

    def main(self, args=None, *rest, **options):
        if args is None:
            type(self).exiting_at_once = True
            sys.unraisablehook = _redeliver_interrupt
        try:
            return super().main(args, *rest, **options)
        except SystemExit as exit:
            if args is None and exit.code == 130:
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(130)
            raise

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        finally:
            if type(self).exiting_at_once:
                # The command has said all it has to say: a Ctrl-C from here on (click's exit,
                # the interpreter's teardown) would only replace its exit status, without a
                # word (130) or with click's "Aborted!" (1).
                signal.signal(signal.SIGINT, signal.SIG_IGN)


@click.group(cls=_Commands)
@click.version_option(package_name="robust-adp")
def main() -> None:
    """Robust adaptive dynamic programming on JAX: simulate, reproduce, sweep, tune."""


@main.command()
@click.argument("config", type=click.Path(dir_okay=False))
@click.option(
    "--set",
    "overrides",
    multiple=True,
    metavar="KEY=VALUE",
    help="Override a config value, e.g. --set sim.t1=60 (repeatable).",
)
@click.option(
    "--out",
    "out_dir",
    type=_OUT,
    default=None,
    help="Run directory (default runs/<config name>).",
)
@click.option("--no-figures", is_flag=True, help="Skip the figures.")
@_figure_format_option
@click.option("--quiet", is_flag=True, help="No messages but the result line.")
@_progress_option
def run(config, overrides, out_dir, no_figures, figure_format, quiet, progress):
    """Simulate one study CONFIG and write its run directory (whole, or not at all)."""
    out = Path(out_dir) if out_dir else Path("runs") / Path(config).stem
    with _writing(out, f"{out} unchanged", inside=False):
        _simulate_and_write(config, overrides, out, no_figures, quiet, progress, figure_format)


def _phase_line(message: str) -> None:
    _echo(message, err=True)


def _phase_echo(quiet: bool):
    """Where the phase lines go (`robust_adp.phases`): stderr, or nowhere with `--quiet`."""
    return None if quiet else _phase_line


def _simulate_and_write(config, overrides, out, no_figures, quiet, progress, figure_format):
    from .. import phases

    with phases.recording(_phase_echo(quiet)) as recorded:
        export_cache = _setup_jax()  # float64 before the config's arrays are built
        from ._run import replace_problem, run_config, write_run
        from .config import ConfigError, load_config

        recorded.enter("loading", str(config), shown=False)
        spec_given = _not_a_config(config)  # before --out: its line names the right command
        if spec_given:
            _fail(spec_given)
        _refuse_replacing(out, replace_problem(out))
        try:
            study = load_config(config, overrides)
        except ConfigError as error:
            _fail(_not_a_config(config) or str(error))
        if not quiet:
            _echo(f"simulating {config}: {study.sim.t1 - study.sim.t0:g} s ...")
        result = run_config(study, progress=progress, export_cache=export_cache)
        recorded.enter("writing", str(out))
        write_run(result, out, figures=not no_figures, figure_format=figure_format)
        took = recorded.summary()
    from ._run_summary import lqr_lines, notes, result_line

    m = result.metrics
    _echo(result_line(m))
    if not quiet:
        for line in lqr_lines(m["lqr"]) if "lqr" in m else []:
            _echo(line)
        for note in notes(m, result.config.loop):
            _echo(f"note: {note}")
    _echo(f"wrote {out} ({took})")
    if m["status"] != "ok":
        sys.exit(1)


@main.command()
@click.argument("table", required=False)
def kinds(table):
    """List the kinds a config can name in each TABLE (e.g. controller, learner.basis), with
    their keys, read from the components' constructors, and what each key means (and its
    unit), read from their docstrings."""
    import textwrap

    from .config import key_meanings
    from .config import kinds as all_kinds

    tables = all_kinds()
    if table is not None and table not in tables:
        _fail(f"table: unknown {table!r} (one of {', '.join(tables)})")
    meanings = key_meanings()
    for name, entries in tables.items():
        if table is not None and name != table:
            continue
        _echo(f"[{name}]")
        for kind, keys in entries.items():
            if kind:
                _echo(f"  kind = {kind!r}")
            indent = "    " if kind else "  "
            for key, text in keys.items():
                _echo(f"{indent}{key}: {text}")
                meaning = meanings[name][kind].get(key)
                if meaning:
                    pad = indent + "    "
                    _echo(textwrap.fill(meaning, 100, initial_indent=pad, subsequent_indent=pad))


@main.command()
@click.option(
    "--configs",
    "config_dir",
    type=click.Path(file_okay=False),
    default=None,
    help="Directory of the thesis configs (default ./configs or the shipped ones).",
)
@click.option(
    "--out",
    "out_dir",
    type=_OUT,
    default="runs/reproduce",
    help="Output directory.",
)
@click.option("--quiet", is_flag=True, help="No per-study messages, only the table.")
@_progress_option
def reproduce(config_dir, out_dir, quiet, progress):
    """Run the thesis's studies and print the side-by-side table."""
    from .config import ConfigError

    with _writing(Path(out_dir), f"{out_dir} unchanged", inside=False):
        export_cache = _setup_jax()
        from ._reproduce import replace_problem
        from ._reproduce import reproduce as run_all

        _refuse_replacing(Path(out_dir), replace_problem(Path(out_dir)))
        try:
            run_all(
                Path(config_dir) if config_dir else _default_configs(),
                Path(out_dir),
                progress=progress,
                export_cache=export_cache,
                echo=_echo,
                quiet=quiet,
            )
        except ConfigError as error:
            _fail(str(error))
    _echo(f"wrote {out_dir}/table.txt")


@main.command()
@click.argument("configs", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option(
    "--set",
    "overrides",
    multiple=True,
    metavar="KEY=VALUE",
    help="Override a value of every config, e.g. --set sim.t1=10 (repeatable).",
)
@click.option(
    "--out",
    "out_dir",
    type=_OUT,
    default="runs/compare",
    help="Output directory: a run directory per config and the table.",
)
@click.option("--no-figures", is_flag=True, help="Skip the figures.")
@_figure_format_option
@click.option("--quiet", is_flag=True, help="No per-config messages, only the table.")
@_progress_option
def compare(configs, overrides, out_dir, no_figures, figure_format, quiet, progress):
    """Run each of CONFIGS and print their metrics side by side (status, RMSE, E_T, weight
    errors where defined); exit status 1 if a run did not succeed."""
    from .config import ConfigError

    out = Path(out_dir)
    with _writing(out, f"{out} unchanged", inside=False):
        export_cache = _setup_jax()
        from ._compare import compare as run_all
        from ._compare import labels, replace_problem

        _refuse_replacing(out, replace_problem(out, labels(configs)))
        specs = [_not_a_config(config) for config in configs]
        if any(specs):
            _fail(next(spec for spec in specs if spec))
        try:
            rows = run_all(
                configs,
                out,
                overrides=overrides,
                figures=not no_figures,
                figure_format=figure_format,
                progress=progress,
                export_cache=export_cache,
                echo=_echo,
                quiet=quiet,
            )
        except ConfigError as error:
            _fail(str(error))
    _echo(f"wrote {out}/table.txt")
    if any(row["status"] != "ok" for row in rows):
        sys.exit(1)


def _parse_shard(text: str) -> tuple[int, int]:
    try:
        index, count = (int(x) for x in text.split("/"))
    except ValueError:
        _fail(f"--shard {text!r}: expected I/N, e.g. 0/4")
    if count < 1 or not 0 <= index < count:
        _fail(f"--shard {text!r}: need 0 <= I < N")
    return index, count


@main.command()
@click.argument("spec", type=click.Path(dir_okay=False))
@click.option(
    "--out",
    "out_dir",
    type=_OUT,
    default=None,
    help="Sweep directory (default runs/sweeps/<spec name>); rerun to resume. A path ending "
    "in .nc writes that netCDF file at the end, the sweep directory beside it as <name>.sweep.",
)
@click.option(
    "--set",
    "overrides",
    multiple=True,
    metavar="KEY=VALUE",
    help="Override a base-config value for every variant (repeatable).",
)
@click.option(
    "--shard",
    default="0/1",
    metavar="I/N",
    help="Run only the chunks numbered I modulo N (for clusters; shards may share --out).",
)
@click.option(
    "--cpu-devices",
    type=click.IntRange(min=1),
    default=None,
    help="Host devices to split a CPU batch over (default: one per core; with --dask "
    "local:N, each worker's share of the cores).",
)
@click.option(
    "--dask",
    "dask_address",
    default=None,
    metavar="ADDRESS",
    help="Run the chunks as tasks of a Dask cluster: a scheduler address (tcp://host:8786), "
    "or local:N for N local worker processes (at most one per core).",
)
@click.option(
    "--force-workers",
    is_flag=True,
    help="With --dask local:N, start N workers even where N exceeds the cores.",
)
@click.option("--quiet", is_flag=True, help="No phase lines (loading, tracing, ...) on stderr.")
def sweep(spec, out_dir, overrides, shard, cpu_devices, dask_address, force_workers, quiet):
    """Run (or resume) the sweep SPEC: every variant vmapped, chunks sharded over devices,
    written into one zarr store (OUT/results.zarr)."""
    shard_ = _parse_shard(shard)
    if dask_address is not None:
        from .sweep._dask import parse_address

        try:
            parse_address(dask_address, force=force_workers)
        except ValueError as error:
            _fail(str(error))
    out = Path(out_dir) if out_dir else Path("runs") / "sweeps" / Path(spec).stem
    netcdf = None
    if out.suffix == ".nc":
        netcdf, out = out, out.with_suffix(".sweep")
        if netcdf.is_dir():
            _fail(f"--out {netcdf}: is a directory (a path ending in .nc names a netCDF file)")
    _check_out(out)  # before the restart below
    # XLA runs a CPU computation on one core unless the batch is split over host devices
    # (README, Performance). The flag is read when JAX is imported, which has
    # happened by now, so restart the process with it set.
    count = cpu_devices or os.cpu_count() or 1
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = with_cpu_devices(flags, count)
        # -P: the restarted interpreter does not put the working directory first on the
        # import path, so a file there named like a module (xarray.py, robust_adp/) is not
        # imported in place of the installed one.
        argv = [sys.executable, "-P", "-m", "robust_adp.app.cli", *sys.argv[1:]]
        os.execv(sys.executable, argv)
    index, shards = shard_
    # Shards of one sweep may write into one directory: each holds a lock of its own.
    lock = out if shards == 1 else out / f"shard-{index}-of-{shards}"
    # What a Ctrl-C keeps where the sweep's own steps do not say (before it starts, after it
    # has finished): read from the store, since it may land between any two statements.
    netcdf_written = []

    def kept() -> str:
        from .sweep import _store

        try:
            attrs = _store.read_attributes(out)
            finished = len(_store.done(out)) >= int(attrs["num_blocks"]) and "summary" in attrs
        except (ValueError, KeyError, TypeError, OSError):
            finished = False
        if not finished:
            return f"{out} unchanged"
        said = f"the sweep had finished: {out / 'results.zarr'} holds every variant"
        if netcdf is None:
            return said
        if netcdf_written:
            return f"{said}, as does {netcdf}"
        return f"{said}; {netcdf} not written (robust-adp export writes it)"

    from .. import phases

    with _writing(lock, kept), phases.recording(_phase_echo(quiet)) as recorded:
        # float64 before the base configs are built (their arrays are made as they load).
        cache = _setup_jax()
        from .sweep import SpecError, export, run_sweep
        from .sweep._chunks import export_problem, replace_problem

        recorded.enter("loading", str(spec), shown=False)
        _refuse_replacing(out, replace_problem(out))
        if netcdf is not None:
            _refuse_replacing(netcdf, export_problem(netcdf))
        try:
            if dask_address is None:
                result = run_sweep(spec, out, overrides=overrides, shard=shard_, echo=_echo)
            else:
                result = _sweep_on_dask(
                    spec, out, overrides, shard_, dask_address, cpu_devices, cache, force_workers
                )
            if result is not None:
                if netcdf is not None:
                    recorded.enter("writing", str(netcdf))
                    export(out, netcdf)
                    netcdf_written.append(netcdf)
                    _echo(f"wrote {netcdf}")
                status = result["status"].values.astype(str).ravel()
                counts = ", ".join(f"{s} {int((status == s).sum())}" for s in sorted(set(status)))
                _echo(f"{status.size} variants: {counts}")
        except SpecError as error:
            _fail(str(error))
        took = recorded.summary()
    _echo(f"took {took}")


def _sweep_on_dask(spec, out, overrides, shard, address, cpu_devices, cache, force_workers):
    """`run_sweep` with its chunks as tasks of the Dask cluster at `address`, once the spec
    has been checked (before any cluster is started or reached)."""
    from .sweep._dask import WorkerFailed, dask_client
    from .sweep._tasks import prepare

    prepare(spec, overrides)
    from .sweep import run_sweep

    cache = None if cache is None else cache.parent
    try:
        with dask_client(
            address,
            cpu_devices=cpu_devices,
            equinox_errors="nan",
            cache=cache,
            force_workers=force_workers,
        ) as client:
            return run_sweep(spec, out, overrides=overrides, shard=shard, echo=_echo, client=client)
    except WorkerFailed as error:
        _fail(str(error))
    except OSError as error:
        _fail(f"--dask {address}: {error}")


@main.command()
@click.argument("spec", type=click.Path(dir_okay=False, exists=True))
@click.option(
    "--out",
    "out_dir",
    type=_OUT,
    default=None,
    help="Run directory (default runs/tune/<spec name>).",
)
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Override the base.")
@click.option("--iterations", type=click.IntRange(min=0), default=None, help="Override the budget.")
@click.option("--quiet", is_flag=True, help="No phase lines (loading, tracing, ...) on stderr.")
def tune(spec, out_dir, overrides, iterations, quiet):
    """Tune loop leaves by gradient descent through the rollout, as the tuning SPEC says."""
    from .. import phases

    out = Path(out_dir) if out_dir else Path("runs") / "tune" / Path(spec).stem
    with _writing(out, f"{out} unchanged"), phases.recording(_phase_echo(quiet)) as recorded:
        _setup_jax()  # float64 before the base config's arrays are built
        from ..tune import TuneError
        from .tune import run_tune

        recorded.enter("loading", str(spec), shown=False)
        try:
            run_tune(spec, out, overrides=overrides, iterations=iterations, echo=_echo)
        except TuneError as error:
            _fail(str(error))
        took = recorded.summary()
    click.echo(f"took {took}")


@main.command()
@click.argument("sources", nargs=-1, required=True, type=click.Path(file_okay=False))
@click.option(
    "--out",
    "out_dir",
    type=_OUT,
    required=True,
    help="The sweep directory to merge into (may be one of SOURCES).",
)
def merge(sources, out_dir):
    """Merge the shard directories SOURCES of one sweep into one store (OUT/results.zarr)."""
    with _writing(Path(out_dir), f"{out_dir} unchanged"):
        from .sweep import SpecError
        from .sweep import merge as merge_sweep

        try:
            if merge_sweep([Path(s) for s in sources], Path(out_dir), echo=_echo) is None:
                sys.exit(1)
        except (SpecError, FileNotFoundError) as error:
            _fail(str(error))


@main.command()
@click.argument("source", type=click.Path(exists=True))
@click.argument("netcdf", type=click.Path())
def export(source, netcdf):
    """Write the results of the finished sweep SOURCE (its directory or results.zarr) to the
    netCDF file NETCDF (whole, or not at all)."""
    path = Path(netcdf)
    if path.is_dir():
        _fail(f"NETCDF {path}: is a directory, not a netCDF file")
    with _writing(path, f"{path} unchanged", file=True, option=None):
        from .sweep import SpecError
        from .sweep import export as export_results

        try:
            export_results(Path(source), path)
        except SpecError as error:
            _fail(str(error))
    _echo(f"wrote {path}")


@main.command()
@click.argument("result", type=click.Path(exists=True))
@click.option(
    "--out",
    "out_dir",
    type=_OUT,
    default=None,
    help="Where to write the figures (default: next to the results).",
)
@_figure_format_option
def plot(result, out_dir, figure_format):
    """Plot a sweep's results (its directory, results.zarr or a netCDF export): sensitivity
    curves, heatmaps, histograms."""
    path = Path(result)
    if path.is_dir() and path.suffix != ".zarr":
        found = [path / name for name in ("results.zarr", "results.nc") if (path / name).exists()]
        if not found:
            _fail(f"{path}: no results.zarr or results.nc (has the sweep finished?)")
        path = found[0]
    out = Path(out_dir) if out_dir else path.parent
    with _writing(out, f"{out} unchanged"):
        from .sweep import SpecError
        from .sweep._plot import plot_sweep

        try:
            written = plot_sweep(path, out, figure_format=figure_format)
        except SpecError as error:
            _fail(str(error))
    for figure in written:
        _echo(f"wrote {figure}")


if __name__ == "__main__":
    main()
