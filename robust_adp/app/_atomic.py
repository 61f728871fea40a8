"""Outputs that are whole or absent: atomic files and directories, and one writer at a time.

Every file that outlives an interruption is written under a temporary name beside it, unique
to the process (`.NAME.PID-TOKEN.tmp`), synced, and renamed over its final name
(`os.replace`), so that a reader, or the next run after a kill, sees the previous file or the
new one, never part of one. A run directory is built the same way, as a fresh temporary
directory beside its final path that is renamed into place. Ctrl-C is held for the few
instructions of a rename pair that must not be split.

`OutputLock` is an advisory lock beside an output (`.NAME.lock`, `fcntl.flock`) that a second
robust-adp process respects: it refuses with the holder's pid instead of writing into the same
place. The lock dies with its process, so a killed run leaves no stale lock.

A write the disk refuses (full, over quota, failing: `DISK_ERRORS`), in the writers here or in
the block of one of their context managers, is raised as `WriteFailed`, one line naming the
file, after the temporaries are removed. A file that cannot be synced counts as not written.
netCDF files are serialized in memory and written as bytes (`write_netcdf`): HDF5 then never
writes to the disk itself, where a failed write left its file open and the interpreter crashed
as it closed it at exit.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import re
import secrets
import shutil
import signal
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from fnmatch import fnmatch
from pathlib import Path

# `.NAME.PID-TOKEN.tmp` (a file may keep its own suffix after it) and `.NAME.PID-TOKEN.old`.
_TEMPORARY = re.compile(r"^\.(?P<name>.+)\.(?P<pid>\d+)-[0-9a-f]{8}\.(?P<kind>tmp|old)(\.[^.]*)?$")
_LOCK = re.compile(r"^\..+\.lock$")


class OutputLocked(Exception):
    """Another process holds the `OutputLock` of an output; `str(error)` says which."""


class Interrupted(KeyboardInterrupt):
    """A Ctrl-C that says, in `str(error)`, what the interrupted command kept on disk."""


# The errors of a write that the disk refuses: full, over quota, a file beyond what it (or the
# process's RLIMIT_FSIZE) allows, read-only, failing.
DISK_ERRORS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EIO})


class WriteFailed(OSError):
    """A write that the disk refused (`DISK_ERRORS`): `str(error)` is one line naming the file
    and why; `kept`, where the writer knows it, says what the command keeps on disk."""

    def __init__(self, number: int, reason: str, path, kept: str | None = None):
        super().__init__(number, reason, str(path))
        self.kept = kept

    def __str__(self) -> str:
        return f"cannot write {self.filename} ({self.strerror})"

    def keeping(self, kept: str) -> WriteFailed:
        """The same failure, saying that the command keeps `kept`."""
        return WriteFailed(self.errno, self.strerror, self.filename, kept)

    def __reduce__(self):  # as a Dask worker's error, sent to the client
        return WriteFailed, (self.errno, self.strerror, self.filename, self.kept)


def write_failure(
    error: BaseException, path, renamed: Mapping[str, str] | None = None
) -> WriteFailed | None:
    """`error` as a `WriteFailed` if it is a disk's refusal of a write (None otherwise), naming
    the file it names or else `path`; a name that begins with a key of `renamed` (a temporary)
    is given with that key replaced by its value (the final name)."""
    if not isinstance(error, OSError) or error.errno not in DISK_ERRORS:
        return None
    name = str(error.filename if isinstance(error.filename, str | os.PathLike) else path)
    for temporary, final in (renamed or {}).items():
        if name == temporary or name.startswith(temporary + os.sep):
            name = final + name[len(temporary) :]
    if isinstance(error, WriteFailed) and name == error.filename:
        return error
    reason = error.strerror or os.strerror(error.errno)
    return WriteFailed(error.errno, reason, name, getattr(error, "kept", None))


@contextlib.contextmanager
def reporting_write_errors(path, renamed: Mapping[str, str] | None = None) -> Iterator[None]:
    """Raise a disk's refusal of a write in the block as `WriteFailed` (`write_failure`)."""
    try:
        yield
    except OSError as error:
        failure = write_failure(error, path, renamed)
        if failure is None or failure is error:
            raise
        raise failure from None


def temporary_path(path: Path, kind: str = "tmp") -> Path:
    """A name beside `path`, unique to this process and call, that keeps `path`'s suffix (so
    that writers which infer the format from it, such as matplotlib, still do)."""
    path = Path(path)
    token = f"{os.getpid()}-{secrets.token_hex(4)}.{kind}"
    return path.with_name(f".{path.name}.{token}{path.suffix if kind == 'tmp' else ''}")


def fsync(path: Path) -> None:
    """Sync the file or directory `path` to the disk; raises where the disk refuses
    (`DISK_ERRORS`: the file is not written).

    Directories are synced so that the renames in them are durable; some filesystems refuse to
    sync a directory or a file (EINVAL), which then only loses durability, not atomicity."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    except OSError as error:
        if error.errno in DISK_ERRORS:
            raise
    finally:
        os.close(fd)


def fsync_tree(root: Path) -> None:
    """`fsync` every file and directory under `root`."""
    for directory, _, files in os.walk(root):
        for name in files:
            fsync(Path(directory) / name)
        fsync(Path(directory))


@contextlib.contextmanager
def held_interrupt() -> Iterator[None]:
    """Hold Ctrl-C (SIGINT) until the block has run, then deliver it.

    For a pair of renames that must not be split. Python raises `KeyboardInterrupt` between
    any two bytecodes of the main thread; with the handler swapped for one that only records
    the signal, the block runs to its end. Outside the main thread nothing is swapped (signals
    are handled in the main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    received = []
    previous = signal.signal(signal.SIGINT, lambda *args: received.append(args))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.SIG_DFL if previous is None else previous)
        if received:
            if callable(previous):
                previous(*received[0])
            elif previous == signal.SIG_DFL:
                signal.raise_signal(signal.SIGINT)


@contextlib.contextmanager
def atomic_files() -> Iterator[Callable[[Path], Path]]:
    """Yield `stage(path) -> temporary path`; on a normal exit every staged file replaces its
    `path` together (each synced, the renames with Ctrl-C held), on an exception none does and
    the temporaries are removed.

    ```python
    with atomic_files() as stage:
        dataset.to_netcdf(stage(out / "results.nc"))
        stage(out / "sweep.json").write_text(text)
    ```
    """
    staged: list[tuple[Path, Path]] = []

    def stage(path: Path) -> Path:
        tmp = temporary_path(Path(path))
        staged.append((tmp, Path(path)))
        return tmp

    def renamed() -> dict[str, str]:
        return {str(tmp): str(path) for tmp, path in staged}

    def where() -> Path | str:
        return staged[-1][1] if staged else "a staged file"

    try:
        yield stage
        with reporting_write_errors(where(), renamed()):
            for tmp, _ in staged:
                fsync(tmp)
    except BaseException as error:
        for tmp, _ in staged:
            tmp.unlink(missing_ok=True)
        failure = write_failure(error, where(), renamed())
        if failure is None or failure is error:
            raise
        raise failure from None
    with held_interrupt(), reporting_write_errors(where(), renamed()):
        try:
            for tmp, path in staged:
                os.replace(tmp, path)
        finally:
            for tmp, _ in staged:
                tmp.unlink(missing_ok=True)
    with reporting_write_errors(where()):
        for directory in dict.fromkeys(path.parent for _, path in staged):
            fsync(directory)


@contextlib.contextmanager
def atomic_file(path: Path) -> Iterator[Path]:
    """Yield a temporary path to write; it replaces `path` on a normal exit (`atomic_files`)."""
    with atomic_files() as stage:
        yield stage(path)


def write_text(path: Path, text: str) -> None:
    """Replace `path` by a file holding `text`, atomically."""
    with atomic_file(path) as tmp:
        tmp.write_text(text)


def write_netcdf(path: Path, dataset) -> None:
    """Write the xarray `dataset` as the netCDF file `path` (a fresh file, such as a staged
    temporary): serialized in memory by h5netcdf, then written as bytes, so that a full or
    failing disk is an `OSError` of this write. (Written by HDF5 itself, a failed write left
    the file open in HDF5, which crashed the interpreter as it closed it at exit.)"""
    data = dataset.to_netcdf(engine="h5netcdf")
    with reporting_write_errors(path):
        Path(path).write_bytes(data)


def remove_temporaries(directory: Path, name: str | None = None) -> None:
    """Remove the temporaries in `directory` (of `name` only, if given) that a killed process
    left: those whose pid is no longer running. Where the final path is missing and a
    directory set aside for replacement survives (a kill between the two renames of
    `publish_directory`), that previous directory is put back instead."""
    try:
        entries = list(Path(directory).iterdir())
    except OSError:
        return
    for entry in entries:
        match = _TEMPORARY.match(entry.name)
        if match is None or (name is not None and match["name"] != name):
            continue
        if _running(int(match["pid"])):
            continue
        final = entry.with_name(match["name"])
        if match["kind"] == "old" and not os.path.lexists(final):
            with contextlib.suppress(OSError):
                os.rename(entry, final)
            continue
        with contextlib.suppress(OSError):
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()


def _running(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's process
    return True


def publish_directory(tmp: Path, path: Path) -> None:
    """Move the finished directory `tmp` to `path` (beside it), replacing what `path` held.

    The old directory is renamed aside, the new one renamed in, then the old one removed;
    a Ctrl-C cannot fall between the two renames, and if the second fails the first is
    undone. Only a kill in that instant leaves `path` missing, its previous contents beside it
    (`remove_temporaries` puts them back)."""
    with reporting_write_errors(path, {str(tmp): str(path)}):
        fsync_tree(tmp)
    with held_interrupt(), reporting_write_errors(path):
        if not os.path.lexists(path):
            os.rename(tmp, path)
            old = None
        else:
            old = temporary_path(path, "old")
            os.rename(path, old)
            try:
                os.rename(tmp, path)
            except BaseException:
                os.rename(old, path)
                raise
    with reporting_write_errors(path):
        fsync(path.parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


@contextlib.contextmanager
def atomic_directory(path: Path) -> Iterator[Path]:
    """Yield a fresh, empty temporary directory beside `path` to fill; on a normal exit it
    becomes `path` (`publish_directory`), on an exception it is removed and `path` is as it
    was. A symbolic link at `path` is followed: its target is replaced. A disk's refusal of a
    write in the block is raised as `WriteFailed`, naming the final path of the file."""
    path = Path(os.path.realpath(path))
    tmp = temporary_path(path)
    with reporting_write_errors(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp.mkdir()
    try:
        with reporting_write_errors(path, {str(tmp): str(path)}):
            yield tmp
        publish_directory(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


class LineLog:
    """A text file grown by whole lines: each `append` writes its line to a file opened for
    appending, then syncs it, so that after a kill the file ends with a complete line; a line
    the disk refuses is cut off again (`WriteFailed`). It starts as `header`, written
    atomically over any earlier file."""

    def __init__(self, path: Path, header: str):
        write_text(path, header)
        self.path = Path(path)
        with reporting_write_errors(self.path):
            self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)

    def append(self, line: str) -> None:
        size = os.fstat(self._fd).st_size
        try:
            with reporting_write_errors(self.path):
                data = memoryview(line.encode())
                while data:  # a write may take part of the line (a disk almost full)
                    data = data[os.write(self._fd, data) :]
                os.fsync(self._fd)
        except BaseException:
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, size)
            raise

    def close(self) -> None:
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def lock_path(path: Path) -> Path:
    """Where the `OutputLock` of `path` lives: `.NAME.lock` beside it (beside the target of a
    symbolic link)."""
    path = Path(os.path.realpath(path))
    return path.with_name(f".{path.name}.lock")


class OutputLock:
    """An exclusive advisory lock on an output path, held by one process at a time.

    `acquire` creates the missing parents of `path` and `.NAME.lock` beside it, takes an
    `fcntl.flock` on it without waiting and writes the pid there; if another process holds
    it, `OutputLocked` says which. It also removes what killed writers of `path` left beside
    it (`remove_temporaries`). `release` deletes the lock file and the parents `acquire`
    created that are still empty. Use it as a context manager."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.file = lock_path(path)
        self._fd: int | None = None
        self._created: list[Path] = []

    def acquire(self) -> OutputLock:
        self._created = [p for p in reversed(self.file.parents) if not p.exists()]
        try:
            self.file.parent.mkdir(parents=True, exist_ok=True)
        except OSError:
            self._remove_created()
            raise
        while True:
            fd = os.open(self.file, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as error:
                holder = os.read(fd, 32).decode(errors="replace").strip()
                os.close(fd)
                if error.errno not in (errno.EAGAIN, errno.EACCES):
                    raise
                self._remove_created()
                pid = f" (pid {holder})" if holder.isdigit() else ""
                raise OutputLocked(f"another robust-adp process is writing it{pid}") from None
            # The holder before us deletes the file as it releases it: a lock on a file no
            # longer at this path locks nothing, so open the path again.
            try:
                if os.stat(self.file).st_ino == os.fstat(fd).st_ino:
                    break
            except FileNotFoundError:
                pass
            os.close(fd)
        try:
            with reporting_write_errors(self.file):
                os.ftruncate(fd, 0)
                os.write(fd, f"{os.getpid()}\n".encode())
        except BaseException:
            self.file.unlink(missing_ok=True)
            os.close(fd)
            self._remove_created()
            raise
        self._fd = fd
        remove_temporaries(self.file.parent, self.file.name[1:-5])
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        self.file.unlink(missing_ok=True)
        os.close(self._fd)
        self._fd = None
        self._remove_created()

    def _remove_created(self) -> None:
        for directory in reversed(self._created):
            try:
                directory.rmdir()
            except OSError:
                break
        self._created = []

    def __enter__(self) -> OutputLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def foreign_entry(
    directory: Path,
    files: Sequence[str],
    directories: Mapping[str, Sequence[str] | None] | None = None,
) -> str | None:
    """The first entry of `directory` that replacing it by a new output would delete but that
    no such output holds: neither a file matching one of `files` (`fnmatch` patterns), nor a
    directory named in `directories` holding only files matching its patterns (None: any),
    nor a temporary or a lock of this module's writers. None if there is none, or no
    directory."""
    directory, directories = Path(directory), directories or {}
    if not directory.is_dir():
        return None
    for entry in sorted(directory.iterdir()):
        if _TEMPORARY.match(entry.name) or _LOCK.match(entry.name):
            continue
        if entry.is_dir() and not entry.is_symlink() and entry.name in directories:
            patterns = directories[entry.name]
            inner = None if patterns is None else foreign_entry(entry, patterns)
            if inner is not None:
                return f"{entry.name}/{inner}"
        elif not (entry.is_file() and any(fnmatch(entry.name, p) for p in files)):
            return entry.name + ("/" if entry.is_dir() else "")
    return None


def unwritable(path: Path, *, inside: bool = True, file: bool = False) -> str | None:
    """Why `path` cannot be made a directory and written (None if it can), checked without
    writing anything: a part of it is a file, or the directory that would be written in is
    not writable. Beside the directory itself (`inside`), its parent must be writable too,
    for the lock file and the rename that publishes it. With `file`, `path` is a file to
    write (or replace) in its parent directory instead."""
    path = Path(path)
    if file:
        if os.path.isdir(path):
            return f"{path} is a directory"
        path = path.parent
    existing = path
    while not os.path.exists(existing):
        if existing == existing.parent:
            break
        existing = existing.parent
    if not os.path.isdir(existing):
        return f"{existing} is not a directory"
    needed = [existing]
    if existing == path and not file:
        needed = [path.parent, path] if inside else [path.parent]
    for directory in needed:
        if not os.access(directory, os.W_OK | os.X_OK):
            return f"{directory} is not writable ({_why_not_writable(directory)})"
    return None


def _why_not_writable(directory: Path) -> str:
    try:
        if os.statvfs(directory).f_flag & os.ST_RDONLY:
            return "read-only file system"
    except OSError:
        pass
    return "permission denied"
