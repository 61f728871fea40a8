"""Mutation testing: how many realistic one-line slips in the package does the test suite catch?

Each mutation in `tools/mutations.toml` replaces one exact piece of text in one file of
`robust_adp/` (a sign, a transposed product, a wrong index, a dropped term) and names the
cheapest pytest selection that should fail because of it. For every mutation this script

1. checks that the original text is still in the file (once, or at the given occurrence);
   otherwise the mutation is `stale` and is not run;
2. copies the repository's tracked and untracked-but-not-ignored files (`git ls-files -co
   --exclude-standard`, taken once at the start, so every mutant sees the same tree) into a
   temporary directory and applies the mutation there; the working tree is only read;
3. runs `python -m pytest -q -x -p no:cacheprovider -n 0 <selection>` in that copy with `PYTHONPATH`
   set to the copy (so the mutated package is imported, not the editable install; a small
   pytest plugin records which `robust_adp` was imported and the run is refused if it is not
   the copy's), `ROBUST_ADP_CACHE=""` and a timeout.

A mutation may leave out its selection: it then runs the fast-suite test files of its module,
from the list's own `[selections]` table or else from `tools/selections.toml` (module path or
glob pattern -> pytest arguments), as a list written blind does (CONTRIBUTING.md).

Outcomes: `killed` (pytest exit 1: a test failed or errored), `survived` (exit 0), `timeout`
(counted as killed), `error` (collection or import error, usage error, the wrong package
imported), `no_tests` (none of the selection's test files exists yet, or the selection
collects no test), `unjudged` (the selection fails without the mutation, so the mutant cannot
be judged), `stale`, `equivalent` (cannot change behaviour; not run). The score is
(killed + timeout) / (total - equivalent - stale - unjudged).

Usage (from the repository root, in its virtual environment):

    python tools/mutate.py --list                 # the mutations and their selections
    python tools/mutate.py --check                # validate the list without running tests
    python tools/mutate.py --smoke                # the copy is what gets imported and tested
    python tools/mutate.py                        # every mutation, one at a time
    python tools/mutate.py --only ID [ID ...] --json report.json
    python tools/mutate.py --file robust_adp/metrics.py -j 2
    python tools/mutate.py --mutations blind.toml --json runs/blind.json
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import datetime
import fnmatch
import hashlib
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_LIST = ROOT / "tools" / "mutations.toml"
DEFAULT_SELECTIONS = ROOT / "tools" / "selections.toml"
PYTEST_ARGS = ["-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", "-n", "0"]
GUARD_MODULE = "_mutation_import_guard"
GUARD_ENV = "MUTATION_IMPORT_RECORD"
# Written into each temporary copy (never into the repository): records the `robust_adp`
# that the test session imported, and stops the session if it is not the copy's.
GUARD_SOURCE = f'''"""Records which robust_adp a mutation-test session imported."""

import os
import sys
from pathlib import Path

import pytest


def _check():
    module = sys.modules.get("robust_adp")
    if module is None:
        return
    location = str(Path(module.__file__).resolve())
    with open(os.environ["{GUARD_ENV}"], "w") as handle:
        handle.write(location)
    copy = str(Path(__file__).resolve().parent)
    if not location.startswith(copy + os.sep):
        pytest.exit(f"robust_adp imported from {{location}}, not from the copy {{copy}}", 3)


def pytest_collection_finish(session):
    _check()


def pytest_sessionfinish(session, exitstatus):
    _check()
'''
KILLED_STATUSES = ("killed", "timeout")
RESULT_RE = re.compile(r"^(FAILED|ERROR) (\S+)(?: - (.*))?$")
SUMMARY_RE = re.compile(r"^=*\s*(.*\bin [0-9.]+s.*?)\s*=*$")


@dataclasses.dataclass
class Mutation:
    """One entry of the mutation list."""

    id: str
    file: str
    original: str
    replacement: str
    description: str
    selection: list[str]
    area: str = ""
    occurrence: int | None = None
    equivalent: str | None = None
    timeout: float | None = None
    note: str = ""

    @classmethod
    def from_table(cls, table: dict, index: int, selections: dict | None = None) -> Mutation:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(table) - known
        if unknown:
            raise ValueError(f"mutation {index + 1}: unknown keys {sorted(unknown)}")
        missing = {"id", "file", "original", "replacement", "description"} - set(table)
        if missing:
            raise ValueError(f"mutation {index + 1}: missing keys {sorted(missing)}")
        selection = table.get("selection")
        if selection is None:
            selection = selections_of(table["file"], selections or {})
            if selection is None:
                raise ValueError(
                    f"mutation {table['id']}: no selection, and no [selections] key matches "
                    f"{table['file']}"
                )
        selection = as_arguments(selection, f"mutation {table['id']}: selection")
        return cls(**{**table, "selection": selection})


@dataclasses.dataclass
class Outcome:
    """What happened to one mutation."""

    id: str
    file: str
    area: str
    status: str
    seconds: float = 0.0
    selection: list[str] = dataclasses.field(default_factory=list)
    returncode: int | None = None
    detail: str = ""
    summary: str = ""
    description: str = ""


def as_arguments(value, what: str) -> list[str]:
    """Pytest arguments from a TOML list of strings or one shell-quoted string."""
    if isinstance(value, str):
        value = shlex.split(value)
    if not value or not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise ValueError(f"{what} must be a non-empty list of strings")
    return list(value)


def selections_of(file: str, selections: dict) -> list[str] | None:
    """The selection `selections` gives a module: its exact path's, else the first glob
    pattern's that matches it (in the table's order); None if none does."""
    if file in selections:
        return selections[file]
    for pattern, selection in selections.items():
        if fnmatch.fnmatchcase(file, pattern):
            return selection
    return None


def load_selections(data: dict, path: Path) -> dict[str, list[str]]:
    """The list's own `[selections]` table, else that of `tools/selections.toml`."""
    table = data.get("selections")
    if table is None and DEFAULT_SELECTIONS.is_file():
        with DEFAULT_SELECTIONS.open("rb") as handle:
            table, path = tomllib.load(handle).get("selections", {}), DEFAULT_SELECTIONS
    if not isinstance(table or {}, dict):
        raise ValueError(f"{path}: [selections] must be a table")
    return {k: as_arguments(v, f"{path}: selections.{k}") for k, v in (table or {}).items()}


def load_mutations(path: Path) -> list[Mutation]:
    with path.open("rb") as handle:
        data = tomllib.load(handle)
    unknown = set(data) - {"mutation", "selections"}
    if unknown:
        raise ValueError(f"{path}: unknown tables {sorted(unknown)}")
    tables = data.get("mutation", [])
    selections = load_selections(data, path)
    mutations = [Mutation.from_table(t, i, selections) for i, t in enumerate(tables)]
    ids = [m.id for m in mutations]
    duplicates = sorted({i for i in ids if ids.count(i) > 1})
    if duplicates:
        raise ValueError(f"duplicate mutation ids: {duplicates}")
    return mutations


def tracked_files(root: Path) -> list[str]:
    """Tracked and untracked-but-not-ignored files that exist in the working tree."""
    listing = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard", "-z"],
        cwd=root,
        check=True,
        capture_output=True,
    ).stdout.decode()
    names = sorted({n for n in listing.split("\0") if n})
    return [n for n in names if (root / n).is_file()]


def snapshot(root: Path, destination: Path) -> None:
    """Copy the repository's files into `destination` (the pristine tree of this run)."""
    for name in tracked_files(root):
        target = destination / name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(root / name, target)


def locate(text: str, mutation: Mutation) -> tuple[int | None, str]:
    """Offset of the text to replace, or None and why the mutation is stale."""
    count = text.count(mutation.original)
    if count == 0:
        return None, "original text not found"
    if mutation.occurrence is None:
        if count > 1:
            return None, f"original text occurs {count} times; give `occurrence`"
        return text.index(mutation.original), ""
    if not 1 <= mutation.occurrence <= count:
        return None, f"occurrence {mutation.occurrence} asked, the text occurs {count} times"
    offset = -1
    for _ in range(mutation.occurrence):
        offset = text.index(mutation.original, offset + 1)
    return offset, ""


def mutated_source(tree: Path, mutation: Mutation) -> tuple[str | None, str]:
    """The mutated file's text, or None and why the mutation cannot be applied."""
    path = tree / mutation.file
    if not path.is_file():
        return None, f"{mutation.file} does not exist"
    text = path.read_text()
    offset, reason = locate(text, mutation)
    if offset is None:
        return None, reason
    end = offset + len(mutation.original)
    return text[:offset] + mutation.replacement + text[end:], ""


def line_of(tree: Path, mutation: Mutation) -> int | None:
    text = (tree / mutation.file).read_text()
    offset, _ = locate(text, mutation)
    return None if offset is None else text.count("\n", 0, offset) + 1


def present_selection(tree: Path, selection: list[str]) -> tuple[list[str], list[str]]:
    """The selection without the test files that do not exist in `tree` (yet)."""
    kept, dropped = [], []
    skip_value = False
    for arg in selection:
        if skip_value:
            kept.append(arg)
            skip_value = False
            continue
        if arg in ("-k", "-m"):
            kept.append(arg)
            skip_value = True
            continue
        path = arg.split("::", 1)[0]
        if not arg.startswith("-") and path.endswith(".py") and not (tree / path).is_file():
            dropped.append(arg)
        else:
            kept.append(arg)
    has_target = any(
        not a.startswith("-") and a.split("::", 1)[0].endswith(".py") for a in kept
    ) or any(not a.startswith("-") and (tree / a).is_dir() for a in kept)
    return (kept if has_target else []), dropped


def make_copy(pristine: Path, workdir: Path) -> Path:
    copy = Path(tempfile.mkdtemp(prefix="mutant-", dir=workdir))
    shutil.copytree(pristine, copy, dirs_exist_ok=True, symlinks=True)
    (copy / f"{GUARD_MODULE}.py").write_text(GUARD_SOURCE)
    return copy


def _kill_group(process: subprocess.Popen) -> None:
    for sig, wait in ((signal.SIGTERM, 10), (signal.SIGKILL, 10)):
        try:
            os.killpg(process.pid, sig)
        except ProcessLookupError:
            return
        try:
            process.wait(timeout=wait)
            return
        except subprocess.TimeoutExpired:
            continue


@dataclasses.dataclass
class PytestRun:
    returncode: int | None
    seconds: float
    output: str
    timed_out: bool
    imported_from: str | None


def run_pytest(
    copy: Path, selection: list[str], timeout: float, python: str, extra_env: dict | None = None
) -> PytestRun:
    """Run the selection in `copy` with the copy's package first on the path."""
    record = copy / ".mutation_import_record"
    env = dict(os.environ)
    env.update(
        PYTHONPATH=str(copy),
        ROBUST_ADP_CACHE="",
        PYTHONDONTWRITEBYTECODE="1",
        **{GUARD_ENV: str(record)},
    )
    env.update(extra_env or {})
    command = [python, *PYTEST_ARGS, "-p", GUARD_MODULE, *selection]
    log = copy / ".mutation_pytest.log"
    began = time.perf_counter()
    timed_out = False
    with log.open("w") as handle:
        process = subprocess.Popen(
            command,
            cwd=copy,
            env=env,
            stdout=handle,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
        )
        try:
            process.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            timed_out = True
            _kill_group(process)
        except BaseException:
            _kill_group(process)
            raise
    seconds = time.perf_counter() - began
    imported = record.read_text().strip() if record.exists() else None
    return PytestRun(
        None if timed_out else process.returncode,
        seconds,
        log.read_text(errors="replace"),
        timed_out,
        imported,
    )


def summary_line(output: str) -> str:
    for line in reversed(output.splitlines()):
        match = SUMMARY_RE.match(line.strip())
        if match:
            return match.group(1)
    return ""


def first_failure(output: str) -> str:
    for line in output.splitlines():
        match = RESULT_RE.match(line.strip())
        if match:
            kind, node, reason = match.groups()
            return f"{kind} {node}" + (f" - {reason[:160]}" if reason else "")
    for line in output.splitlines():
        if "Error" in line or "error" in line:
            return line.strip()[:200]
    return ""


def classify(run: PytestRun, copy: Path) -> tuple[str, str]:
    """Status and detail of a mutant's pytest run."""
    inside = str(copy.resolve()) + os.sep
    if run.imported_from is not None and not run.imported_from.startswith(inside):
        return "error", f"robust_adp was imported from {run.imported_from}, not from the copy"
    if run.timed_out:
        return "timeout", f"no result after {run.seconds:.0f} s"
    code = run.returncode
    if code == 0:
        return "survived", ""
    if code == 1:
        return "killed", first_failure(run.output)
    if code is not None and code < 0:
        return "killed", f"pytest died of signal {-code}"
    names = {2: "collection error or interrupted", 3: "internal error", 4: "usage error"}
    reason = names.get(code, "no tests collected" if code == 5 else f"exit status {code}")
    return "error", f"{reason}: {first_failure(run.output)}".rstrip(": ")


class Runner:
    """Runs baselines and mutants against one pristine copy of the repository."""

    def __init__(self, pristine: Path, workdir: Path, args):
        self.pristine = pristine
        self.workdir = workdir
        self.args = args
        self.baselines: dict[tuple[str, ...], tuple[str, float, str]] = {}
        self.baseline_locks: dict[tuple[str, ...], threading.Lock] = {}
        self.lock = threading.Lock()
        self.echo_lock = threading.Lock()

    def echo(self, message: str) -> None:
        with self.echo_lock:
            print(message, flush=True)

    def timeout_for(self, mutation: Mutation, baseline_seconds: float | None) -> float:
        if mutation.timeout is not None:
            return mutation.timeout
        if self.args.timeout is not None:
            return self.args.timeout
        if baseline_seconds is None:
            return 900.0
        return max(120.0, 3.0 * baseline_seconds + 60.0)

    def baseline(self, selection: list[str]) -> tuple[str, float, str]:
        """`("passed" | "failed", seconds, detail)` of the unmutated selection (run once)."""
        key = tuple(selection)
        with self.lock:
            lock = self.baseline_locks.setdefault(key, threading.Lock())
        with lock:
            if key in self.baselines:
                return self.baselines[key]
            copy = make_copy(self.pristine, self.workdir)
            try:
                run = run_pytest(copy, selection, self.args.baseline_timeout, self.args.python)
                status, detail = classify(run, copy)
            finally:
                shutil.rmtree(copy, ignore_errors=True)
            passed = status == "survived"
            state = "passed" if passed else "no_tests" if run.returncode == 5 else "failed"
            result = (state, run.seconds, "" if passed else detail)
            self.echo(
                f"  baseline {' '.join(selection)}: {result[0]} in {run.seconds:.0f} s"
                + (f" ({status}: {detail})" if not passed else "")
            )
            self.baselines[key] = result
            return result

    def run(self, mutation: Mutation) -> Outcome:
        outcome = Outcome(
            mutation.id,
            mutation.file,
            mutation.area,
            "",
            selection=mutation.selection,
            description=mutation.description,
        )
        if mutation.equivalent is not None:
            outcome.status, outcome.detail = "equivalent", mutation.equivalent
            return outcome
        source, reason = mutated_source(self.pristine, mutation)
        if source is None:
            outcome.status, outcome.detail = "stale", reason
            return outcome
        try:
            compile(source, mutation.file, "exec")
        except SyntaxError as error:
            outcome.status, outcome.detail = "error", f"the mutated file does not compile: {error}"
            return outcome
        selection, dropped = present_selection(self.pristine, mutation.selection)
        outcome.selection = selection or mutation.selection
        missing = f"not in the tree yet: {' '.join(dropped)}" if dropped else ""
        if not selection:
            outcome.status, outcome.detail = "no_tests", missing
            return outcome
        baseline_seconds = None
        if not self.args.skip_baseline:
            state, baseline_seconds, detail = self.baseline(selection)
            if state == "no_tests":
                outcome.status = "no_tests"
                reasons = ("the selection collects no test", missing)
                outcome.detail = "; ".join(d for d in reasons if d)
                return outcome
            if state != "passed":
                outcome.status = "unjudged"
                outcome.detail = f"the selection fails without the mutation ({detail})"
                return outcome
        copy = make_copy(self.pristine, self.workdir)
        try:
            (copy / mutation.file).write_text(source)
            run = run_pytest(
                copy, selection, self.timeout_for(mutation, baseline_seconds), self.args.python
            )
            outcome.status, outcome.detail = classify(run, copy)
            outcome.seconds = run.seconds
            outcome.returncode = run.returncode
            outcome.summary = summary_line(run.output)
            if self.args.keep_logs:
                logs = Path(self.args.keep_logs)
                logs.mkdir(parents=True, exist_ok=True)
                (logs / f"{mutation.id}.log").write_text(run.output)
        finally:
            shutil.rmtree(copy, ignore_errors=True)
        if missing:
            outcome.detail = "; ".join(d for d in (outcome.detail, missing) if d)
        return outcome


def score(outcomes: list[Outcome]) -> dict:
    counts: dict[str, int] = {}
    for o in outcomes:
        counts[o.status] = counts.get(o.status, 0) + 1
    excluded = sum(counts.get(s, 0) for s in ("equivalent", "stale", "unjudged"))
    judged = len(outcomes) - excluded
    killed = sum(counts.get(s, 0) for s in KILLED_STATUSES)
    return {
        "total": len(outcomes),
        "counts": counts,
        "judged": judged,
        "killed_or_timeout": killed,
        "score": killed / judged if judged else None,
    }


def print_table(outcomes: list[Outcome]) -> None:
    width = max([len(o.id) for o in outcomes] + [2])
    print(f"\n{'id':<{width}}  {'status':<10} {'seconds':>7}  detail")
    for o in outcomes:
        seconds = f"{o.seconds:7.1f}" if o.seconds else " " * 7
        print(f"{o.id:<{width}}  {o.status:<10} {seconds}  {o.detail[:110]}")


def print_summary(result: dict, wall: float) -> None:
    counts = ", ".join(f"{k} {v}" for k, v in sorted(result["counts"].items()))
    print(f"\n{result['total']} mutations: {counts}")
    if result["score"] is None:
        print("score: no mutant could be judged")
    else:
        print(
            f"score = (killed + timeout) / (total - equivalent - stale - unjudged) = "
            f"{result['killed_or_timeout']}/{result['judged']} = {result['score']:.1%}"
        )
    print(f"wall time {wall:.0f} s")


def list_mutations(mutations: list[Mutation], tree: Path) -> None:
    for m in mutations:
        line = line_of(tree, m) if (tree / m.file).is_file() else None
        where = f"{m.file}:{line}" if line else f"{m.file} (stale)"
        flag = f"  [equivalent: {m.equivalent}]" if m.equivalent else ""
        print(f"{m.id}  {where}{flag}\n    {m.description}")
        print(f"    - {m.original.strip()}\n    + {m.replacement.strip()}")
        print(f"    selection: {' '.join(m.selection)}")
        if m.note:
            print(f"    note: {m.note}")


def unmapped_modules(tree: Path, selections: dict) -> list[str]:
    """The package's modules that no key of `selections` matches."""
    modules = sorted(p.relative_to(tree).as_posix() for p in (tree / "robust_adp").rglob("*.py"))
    return [m for m in modules if selections_of(m, selections) is None]


def check_mutations(mutations: list[Mutation], tree: Path, selections: dict | None = None) -> int:
    """Validate the list (text found, file compiles, selection files exist) and the
    `[selections]` table it uses (every module matched, its test files there); 1 if a
    problem."""
    problems = 0
    for module in unmapped_modules(tree, selections or {}):
        print(f"{module}: no [selections] key matches it")
        problems += 1
    for key, selection in (selections or {}).items():
        _, dropped = present_selection(tree, selection)
        if dropped:
            print(f"selections.{key}: not in the tree: {' '.join(dropped)}")
            problems += 1
    for m in mutations:
        source, reason = mutated_source(tree, m)
        if source is None:
            print(f"{m.id}: stale: {reason}")
            problems += 1
            continue
        if m.original == m.replacement:
            print(f"{m.id}: the replacement equals the original")
            problems += 1
        try:
            compile(source, m.file, "exec")
        except SyntaxError as error:
            print(f"{m.id}: the mutated file does not compile: {error}")
            problems += 1
        _, dropped = present_selection(tree, m.selection)
        if dropped:
            print(f"{m.id}: selection files not in the tree (yet): {' '.join(dropped)}")
    by_area: dict[str, int] = {}
    for m in mutations:
        by_area[m.area or "?"] = by_area.get(m.area or "?", 0) + 1
    print(f"{len(mutations)} mutations, {sum(m.equivalent is not None for m in mutations)} marked")
    print("equivalent; by area: " + ", ".join(f"{k} {v}" for k, v in sorted(by_area.items())))
    print("no problems" if not problems else f"{problems} problem(s)")
    return 1 if problems else 0


SMOKE_SELECTION = ["tests/test_linalg.py::test_inv_small_matches_numpy"]
SMOKE_MUTATION = Mutation(
    id="smoke_inverse_times_det",
    file="robust_adp/_linalg.py",
    original="return jnp.array([[d, -b], [-c, a]]) / det",
    replacement="return jnp.array([[d, -b], [-c, a]]) * det",
    description="2x2 inverse multiplied by the determinant instead of divided",
    selection=SMOKE_SELECTION,
)


def smoke(pristine: Path, workdir: Path, args) -> int:
    """The unmutated copy passes and imports the copy's package, an obviously broken mutant is
    killed, a session that would import the working tree's package is refused, and the
    working tree's file is untouched."""
    ok = True
    target = ROOT / SMOKE_MUTATION.file
    before = target.read_bytes()
    copy = make_copy(pristine, workdir)
    try:
        run = run_pytest(copy, SMOKE_SELECTION, 600, args.python)
        status, detail = classify(run, copy)
        inside = run.imported_from is not None and run.imported_from.startswith(
            str(copy.resolve()) + os.sep
        )
        passed = status == "survived" and inside
        print(
            f"unmutated copy: {'passed' if status == 'survived' else status} in "
            f"{run.seconds:.0f} s, imported {run.imported_from} "
            f"({'inside' if inside else 'NOT inside'} the copy)"
        )
        ok &= passed
    finally:
        shutil.rmtree(copy, ignore_errors=True)
    runner = Runner(pristine, workdir, args)
    args.skip_baseline = True
    outcome = runner.run(SMOKE_MUTATION)
    print(f"broken mutant: {outcome.status} in {outcome.seconds:.0f} s ({outcome.detail})")
    ok &= outcome.status == "killed"
    # Without the copy's package the editable install would supply the working tree's: the
    # import guard must refuse that session.
    copy = make_copy(pristine, workdir)
    try:
        shutil.rmtree(copy / "robust_adp")
        run = run_pytest(copy, SMOKE_SELECTION, 600, args.python)
        status, detail = classify(run, copy)
        refused = status == "error" and "not from the copy" in detail
        print(f"copy without its package: {status} ({detail[:120]})")
        ok &= refused
    finally:
        shutil.rmtree(copy, ignore_errors=True)
    untouched = target.read_bytes() == before
    print(f"working tree's {SMOKE_MUTATION.file}: {'unchanged' if untouched else 'CHANGED'}")
    ok &= untouched
    print("smoke check passed" if ok else "smoke check FAILED")
    return 0 if ok else 1


def parse_args(argv):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--mutations", type=Path, default=DEFAULT_LIST, help="the TOML list")
    parser.add_argument("--only", nargs="+", metavar="ID", help="run only these mutations")
    parser.add_argument("--file", action="append", help="run only the mutations of this file")
    parser.add_argument("--list", action="store_true", help="print the mutations and exit")
    parser.add_argument("--check", action="store_true", help="validate the list and exit")
    parser.add_argument("--smoke", action="store_true", help="check the copy is what is tested")
    parser.add_argument("-j", "--jobs", type=int, default=1, help="parallel mutants (default 1)")
    parser.add_argument("--json", type=Path, help="write a JSON report here")
    parser.add_argument(
        "--timeout",
        type=float,
        help="seconds per mutant (default: the mutation's own, else 3x its baseline + 60 s, "
        "at least 120 s)",
    )
    parser.add_argument(
        "--baseline-timeout", type=float, default=1800.0, help="seconds per baseline run"
    )
    parser.add_argument(
        "--skip-baseline", action="store_true", help="do not run the unmutated selections first"
    )
    parser.add_argument("--keep-logs", metavar="DIR", help="keep each mutant's pytest output")
    parser.add_argument(
        "--selection",
        metavar="ARGS",
        help="run every chosen mutation against these pytest arguments instead of its own "
        "selection (one shell-quoted string), e.g. to see whether a survivor is killed elsewhere",
    )
    parser.add_argument("--python", default=sys.executable, help="interpreter that runs pytest")
    return parser.parse_args(argv)


def select(mutations: list[Mutation], args) -> list[Mutation]:
    chosen = mutations
    if args.only:
        known = {m.id for m in mutations}
        unknown = [i for i in args.only if i not in known]
        if unknown:
            raise SystemExit(f"unknown mutation ids: {unknown}")
        chosen = [m for m in chosen if m.id in args.only]
    if args.file:
        files = {Path(f).as_posix() for f in args.file}
        chosen = [m for m in chosen if m.file in files]
    if args.selection:
        override = shlex.split(args.selection)
        chosen = [dataclasses.replace(m, selection=override) for m in chosen]
    return chosen


def list_provenance(path: Path) -> dict:
    """Which list was run: its path, the sha256 of its text and the last commit that changed
    it (None where it is not tracked here or has changes not committed)."""
    path = Path(path).resolve()
    record = {"path": str(path), "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}
    try:
        relative = path.relative_to(ROOT)
        commit = subprocess.run(
            ["git", "log", "-1", "--format=%H", "--", str(relative)],
            cwd=ROOT, check=True, capture_output=True, text=True,
        ).stdout.strip()  # fmt: skip
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--", str(relative)],
            cwd=ROOT, check=True, capture_output=True, text=True,
        ).stdout.strip()  # fmt: skip
    except (ValueError, OSError, subprocess.CalledProcessError):
        commit, dirty = "", ""
    record["commit"] = commit if commit and not dirty else None
    return record


def main(argv=None) -> int:
    args = parse_args(argv)
    with args.mutations.open("rb") as handle:
        selections = load_selections(tomllib.load(handle), args.mutations)
    mutations = select(load_mutations(args.mutations), args)
    if args.list:
        list_mutations(mutations, ROOT)
        return 0
    if args.check:
        return check_mutations(mutations, ROOT, selections)
    began = time.perf_counter()
    started = datetime.datetime.now().isoformat(timespec="seconds")
    with tempfile.TemporaryDirectory(prefix="robust-adp-mutation-") as scratch:
        workdir = Path(scratch)
        pristine = workdir / "pristine"
        # The tree the mutants are judged against: HEAD plus the uncommitted changes.
        commit, changed = _git_head(), _git_changes()
        snapshot(ROOT, pristine)
        if args.smoke:
            return smoke(pristine, workdir, args)
        runner = Runner(pristine, workdir, args)
        print(f"{len(mutations)} mutation(s), {args.jobs} at a time")
        outcomes: list[Outcome | None] = [None] * len(mutations)

        def one(index: int) -> None:
            mutation = mutations[index]
            outcome = runner.run(mutation)
            outcomes[index] = outcome
            runner.echo(
                f"[{sum(o is not None for o in outcomes)}/{len(mutations)}] {mutation.id}: "
                f"{outcome.status} ({outcome.seconds:.0f} s) {outcome.detail[:100]}"
            )

        if args.jobs <= 1:
            for index in range(len(mutations)):
                one(index)
        else:
            with concurrent.futures.ThreadPoolExecutor(args.jobs) as pool:
                list(pool.map(one, range(len(mutations))))
        done = [o for o in outcomes if o is not None]
    wall = time.perf_counter() - began
    result = score(done)
    print_table(done)
    print_summary(result, wall)
    survivors = [o for o in done if o.status in ("survived", "no_tests")]
    if survivors:
        print("\nsurvivors (a test that should kill them is missing):")
        for o in survivors:
            print(f"  {o.id}: {' '.join(o.selection)}")
    if args.json:
        report = {
            "started": started,
            "commit": commit,
            "uncommitted": changed,
            "mutations": list_provenance(args.mutations),
            "python": sys.version.split()[0],
            "cpus": os.cpu_count(),
            "jobs": args.jobs,
            "wall_seconds": wall,
            **result,
            "baselines": [
                {"selection": list(k), "status": v[0], "seconds": v[1], "detail": v[2]}
                for k, v in runner.baselines.items()
            ],
            "mutants": [dataclasses.asdict(o) for o in done],
        }
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    return 0


def _git_changes() -> list[str]:
    """`git status --porcelain` lines of the working tree (its uncommitted changes)."""
    try:
        status = subprocess.run(
            ["git", "status", "--porcelain"], cwd=ROOT, check=True, capture_output=True, text=True
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        return []
    return [line for line in status.splitlines() if line]


def _git_head() -> str | None:
    try:
        return subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=ROOT, check=True, capture_output=True, text=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


if __name__ == "__main__":
    sys.exit(main())
