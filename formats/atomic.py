"""Atomic writes: a reader sees the old file or the whole new one, never a part.

A writer holds an advisory lock on its own temporary file while it lives, so the next
successful write of the same output can tell a dead writer's leftover (unlocked) from a
live one's and remove it.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import re
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path

BEFORE_RENAME: list[Callable[[Path, Path], None]] = []
"""Called with (temporary, target) just before each rename into place: the crash tests'
hook (they kill the writer there); empty in normal use."""


def remove_stale_temporaries(target: str | Path, names: str | None = None) -> list[Path]:
    """Remove the temporaries of `target` that no live writer holds (a killed run's).

    `names`, a regular expression of file names, widens that to every output of one family
    beside `target` (outputs named by generation, as a profile's samples sidecars)."""
    target = Path(target)
    pattern = re.compile(rf"\.(?:{names or re.escape(target.name)})\.[a-z0-9_]{{8}}\.tmp")
    removed = []
    for path in target.parent.glob(".*.tmp"):
        if not pattern.fullmatch(path.name):
            continue
        try:
            fd = os.open(path, os.O_RDONLY)
        except FileNotFoundError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            continue  # a live writer's
        else:
            with contextlib.suppress(FileNotFoundError):
                path.unlink()
            removed.append(path)
        finally:
            os.close(fd)
    return removed


def _naming(exc: OSError, tmp: str, target: Path) -> OSError:
    """The error with the real output as its file (not the temporary), e.g. a full disk."""
    if exc.filename not in (None, tmp):
        return exc
    what = exc.strerror or " ".join(str(exc).split()) or type(exc).__name__
    return type(exc)(exc.errno, what, str(target))


@contextlib.contextmanager
def atomic_output(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside `path`; on success fsync it and rename it into place.

    On any error the temporary file is removed and `path` is left as it was; an OSError
    about the temporary file (a full disk) names `path` instead. After a successful rename
    the stale temporaries of killed writers of `path` are removed.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)  # held until closed: "a live writer's"
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp's 0600 would make outputs private by accident
        try:
            yield Path(tmp)
            with open(tmp, "rb") as f:
                os.fsync(f.fileno())
            for hook in BEFORE_RENAME:
                hook(Path(tmp), target)
            os.replace(tmp, target)
        except BaseException as exc:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            if isinstance(exc, OSError):
                raise _naming(exc, tmp, target) from exc
            raise
    finally:
        os.close(fd)
    dir_fd = os.open(target.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    remove_stale_temporaries(target)
