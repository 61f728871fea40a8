"""What a command is doing while it does it: one line on stderr as each phase begins (loading,
tracing, compiling, simulating, writing) with the time since the process started, and the
durations of the phases for the run's summary.

The command line starts a `Phases` for itself (`start`); the library's engines announce their
phases with `enter`, which does nothing when no command has started one (a library call is
silent). The phases follow one another: each `enter` ends the phase before it, so their
durations add up to the process's wall time. JAX's own durations (tracing, lowering to
StableHLO, XLA's compile, reading the compilation cache) are added to the phase during which
JAX reports them.

With `ROBUST_ADP_TIMINGS=FILE` in the environment, a command appends its phases to FILE as
one JSON line when it ends (benchmarks/latency.py reads them).
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import threading
import time
from collections.abc import Callable

_IMPORTED = time.time()

# JAX's monitoring events, by the name a phase's record gives their total.
_JAX_EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace_s",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
    "/jax/core/compile/backend_compile_duration": "xla_compile_s",
    "/jax/compilation_cache/cache_retrieval_time_sec": "compilation_cache_read_s",
}


def process_start() -> float:
    """The Unix time at which this process started (from `/proc` on Linux, to 10 ms; where
    that cannot be read, the time this module was imported)."""
    try:
        with open("/proc/self/stat") as file:
            fields = file.read().rpartition(")")[2].split()
        since_boot = int(fields[19]) / os.sysconf("SC_CLK_TCK")
        return time.time() - (time.clock_gettime(time.CLOCK_BOOTTIME) - since_boot)
    except (OSError, ValueError, IndexError, AttributeError):
        return _IMPORTED


class Phases:
    """The phases of one command, from the start of its process. `echo` (None: silent) gets
    one line as each phase begins: `[  2.4 s] tracing the solve`."""

    def __init__(self, echo: Callable[[str], None] | None = None, origin: float | None = None):
        self.origin = process_start() if origin is None else origin
        self.echo = echo
        self.records: list[dict] = []
        self._lock = threading.RLock()
        self._shown: tuple[str, str] | None = None
        self.notes = False  # whether `note` prints
        self.enter("start-up", "interpreter and imports", shown=False, at=self.origin)

    def elapsed(self) -> float:
        """Seconds since the process started."""
        return time.time() - self.origin

    def enter(self, phase: str, what: str = "", *, shown: bool = True, at: float | None = None):
        """End the current phase and begin `phase` (`what` says on what); its line is printed
        unless `shown` is false or it repeats the line before (threads entering one phase)."""
        with self._lock:
            now = time.time() if at is None else at
            self._close(now)
            self.records.append(
                {"phase": phase, "what": what, "start_s": now - self.origin, "seconds": None}
            )
            if shown and self.echo is not None and self._shown != (phase, what):
                self._shown = (phase, what)
                self.echo(f"[{now - self.origin:6.1f} s] {phase}" + (f" {what}" if what else ""))

    def note(self, message: str) -> None:
        """A line within the current phase (where `notes` is on), e.g. a device's share of a
        sweep's only chunk finishing."""
        if self.notes and self.echo is not None:
            with self._lock:
                self.echo(f"[{self.elapsed():6.1f} s]   {message}")

    def _close(self, now: float) -> None:
        if self.records and self.records[-1]["seconds"] is None:
            self.records[-1]["seconds"] = max(0.0, now - self.origin - self.records[-1]["start_s"])

    def add_jax_duration(self, event: str, seconds: float) -> None:
        name = _JAX_EVENTS.get(event)
        if name is None:
            return
        with self._lock:
            record = self.records[-1]
            record[name] = record.get(name, 0.0) + seconds

    def totals(self) -> dict[str, float]:
        """Seconds per phase (summed over its records), in the order the phases began, the
        current one up to now."""
        with self._lock:
            out: dict[str, float] = {}
            now = self.elapsed()
            for record in self.records:
                seconds = record["seconds"]
                if seconds is None:
                    seconds = max(0.0, now - record["start_s"])
                out[record["phase"]] = out.get(record["phase"], 0.0) + seconds
            return out

    def summary(self) -> str:
        """`11.0 s: start-up 2.4 s, loading 0.7 s, ...`: the wall time so far and its phases."""
        parts = [f"{name} {seconds:.1f} s" for name, seconds in self.totals().items()]
        return f"{self.elapsed():.1f} s: " + ", ".join(parts)

    def report(self) -> dict:
        """The whole record: wall time, totals per phase and every phase with JAX's durations."""
        with self._lock:
            records = [dict(r) for r in self.records]
        return {"wall_s": self.elapsed(), "phases": self.totals(), "records": records}


_ACTIVE: list[Phases | None] = [None]
_LISTENING: list[bool] = [False]


@contextlib.contextmanager
def recording(echo: Callable[[str], None] | None = None):
    """Record this process's phases for the block (the command line's commands do): a
    `Phases` whose `start-up` lasts until the command enters its first phase (`loading`,
    once its imports are done); JAX's durations are added as they are reported. At the
    end, with `ROBUST_ADP_TIMINGS` set, its report is appended there."""
    import jax  # part of the start-up

    phases = Phases(echo)
    if not _LISTENING[0]:
        jax.monitoring.register_event_duration_secs_listener(_listen)
        _LISTENING[0] = True
    _ACTIVE[0] = phases
    try:
        yield phases
    finally:
        _ACTIVE[0] = None
        path = os.environ.get("ROBUST_ADP_TIMINGS")
        if path:
            _append_report(phases, path)


def _listen(event: str, duration: float, **kwargs) -> None:
    phases = _ACTIVE[0]
    if phases is not None:
        phases.add_jax_duration(event, duration)


def _append_report(phases: Phases, path: str) -> None:
    phases.enter("end", shown=False)
    line = json.dumps({"argv": sys.argv[1:], **phases.report()})
    try:
        with open(path, "a") as file:
            file.write(line + "\n")
    except OSError as error:
        print(f"warning: ROBUST_ADP_TIMINGS {path}: {error.strerror or error}", file=sys.stderr)


def enter(phase: str, what: str = "", *, shown: bool = True) -> None:
    """Begin `phase` of the command being recorded (nothing outside one)."""
    phases = _ACTIVE[0]
    if phases is not None:
        phases.enter(phase, what, shown=shown)


def note(message: str) -> None:
    """A line within the current phase of the command being recorded (`Phases.note`)."""
    phases = _ACTIVE[0]
    if phases is not None:
        phases.note(message)


def active() -> Phases | None:
    """The phases being recorded, None outside a command."""
    return _ACTIVE[0]


def count(n: int, noun: str) -> str:
    """`n` with `noun` in the singular for one, else the plural (`noun` + "s"), as the phase
    lines and summaries print counts."""
    return f"{n} {noun}" + ("" if n == 1 else "s")
