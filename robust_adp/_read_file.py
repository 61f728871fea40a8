"""Reading a file that a user or an earlier process left: a regular file, of bounded size.

A path given as a config, an `extends` parent, a spec or a marker may name a FIFO (reading it
waits for a writer forever), a device (`/dev/zero` never ends) or a file far larger than any
such input. `read_regular_file` opens it without waiting (`O_NONBLOCK`, which a FIFO needs to
open at once and a regular file ignores), refuses anything but a regular file, and reads at
most `limit` bytes.
"""

import os
import stat
from pathlib import Path

_KINDS = (
    (stat.S_ISDIR, "a directory"),
    (stat.S_ISFIFO, "a FIFO"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
)


class NotARegularFile(ValueError):
    """A path that is not a regular file of at most the size allowed; `str(error)` says what
    it is instead (`a FIFO`, `larger than 64 MiB`)."""


def _size(limit: int) -> str:
    return f"{limit / 2**20:g} MiB" if limit >= 2**20 else f"{limit} bytes"


def read_regular_file(path: Path, limit: int) -> bytes:
    """The bytes of the regular file `path` (a symbolic link is followed): `NotARegularFile`
    where it is something else or holds more than `limit` bytes, `OSError` where it cannot
    be opened or read."""
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            kind = next((name for test, name in _KINDS if test(info.st_mode)), "something")
            raise NotARegularFile(f"{kind}, not a regular file")
        if info.st_size > limit:
            raise NotARegularFile(f"larger than {_size(limit)}")
        chunks, size = [], 0
        while size <= limit:  # a file that grows as it is read stops at the limit too
            chunk = os.read(fd, min(2**20, limit + 1 - size))
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
        if size > limit:
            raise NotARegularFile(f"larger than {_size(limit)}")
        return b"".join(chunks)
    finally:
        os.close(fd)
