"""Reading a whole file that an attacker may have chosen: a regular file (not a FIFO, a
device or a folder, which could block a reader or never end) of at most a given size."""

from __future__ import annotations

import os
import stat
from pathlib import Path

from formats.errors import FormatError


def read_limited(path: str | Path, limit: int, follow_links: bool = True) -> bytes:
    """The bytes of regular file `path`, FormatError (one line, naming it) when it is missing,
    unreadable, not a regular file (a link too, unless `follow_links`) or over `limit`."""
    flags = os.O_RDONLY | os.O_NONBLOCK | (0 if follow_links else os.O_NOFOLLOW)
    try:
        fd = os.open(path, flags)
    except FileNotFoundError:
        raise FormatError(f"{path}: missing") from None
    except OSError as exc:
        raise FormatError(f"{path}: unreadable ({exc.strerror or exc})") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise FormatError(f"{path}: not a regular file")
        if info.st_size > limit:
            raise FormatError(f"{path}: {info.st_size} bytes, more than the {limit} allowed")
        with os.fdopen(os.dup(fd), "rb") as f:
            data = f.read(limit + 1)
    except OSError as exc:
        raise FormatError(f"{path}: unreadable ({exc.strerror or exc})") from None
    finally:
        os.close(fd)
    if len(data) > limit:  # grew while read
        raise FormatError(f"{path}: more than the {limit} bytes allowed")
    return data
