"""Atomic writes: a reader sees the old file or the whole new one, never a part; likewise a
folder of files (`atomic_directory`), replaced whole.

A writer holds an advisory lock on its own temporary file while it lives, so the next
successful write of the same output can tell a dead writer's leftover (unlocked) from a
live one's and remove it.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import fcntl
import os
import re
import shutil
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
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp's 0600 would make outputs private by accident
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
    _fsync(target.parent)
    remove_stale_temporaries(target)


def _fsync_tree(root: Path) -> None:
    """fsync every file and folder under `root` (itself included), folders after their
    contents."""
    for folder, _, files in os.walk(root, topdown=False):
        for name in files:
            _fsync(Path(folder) / name)
        _fsync(Path(folder))


def _fsync(path: Path) -> None:
    """fsync a file or a folder (its entries) by path."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


_AT_FDCWD = -100
_RENAME_EXCHANGE = 2


def exchange(a: Path, b: Path) -> bool:
    """Swap two existing paths in one step (Linux renameat2 RENAME_EXCHANGE); False where
    the C library or the file system does not offer it."""
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    renameat2.argtypes = [
        ctypes.c_int,
        ctypes.c_char_p,
        ctypes.c_int,
        ctypes.c_char_p,
        ctypes.c_uint,
    ]
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP):
        return False
    raise OSError(code, os.strerror(code), str(b))


@contextlib.contextmanager
def atomic_directory(path: str | Path) -> Iterator[Path]:
    """Yield an empty temporary folder beside `path`; on success fsync everything in it and
    put it in place of `path` in one step: a rename when `path` does not exist, else an
    exchange (`exchange`) after which the old folder is removed. Every lookup of a path
    under `path` then finds the old folder or the whole new one, never a part. Where the
    exchange is not offered, the old folder is renamed aside first (a lookup between the two
    renames finds no folder, still never a mix).

    On any error the temporary folder is removed and `path` is left as it was. The caller
    decides whether an existing `path` may be replaced and holds its lock
    (formats.outputs.output_lock), so temporaries of killed writers found here are stale and
    are removed.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    ours = re.compile(rf"\.{re.escape(target.name)}\.[a-z0-9_]{{8}}\.tmpdir(?:\.old\.tmpdir)?")
    for stale in target.parent.glob(".*.tmpdir"):
        if ours.fullmatch(stale.name):
            shutil.rmtree(stale, ignore_errors=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{target.name}.", suffix=".tmpdir", dir=target.parent))
    try:
        os.chmod(staging, 0o777 & ~_umask())  # mkdtemp's 0700 would make the output private
        yield staging
        _fsync_tree(staging)
        if not target.exists():
            os.rename(staging, target)
        elif not exchange(staging, target):  # else staging now holds the old folder
            _swap_by_renames(staging, target)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    _fsync(target.parent)


def _swap_by_renames(new: Path, target: Path) -> None:
    """Put `new` in place of the folder `target` where they cannot be exchanged: `target`
    aside, `new` in, and `new`'s path then holds the old folder (restored if the second
    rename fails)."""
    aside = new.with_name(f"{new.name}.old.tmpdir")
    os.rename(target, aside)
    try:
        os.rename(new, target)
    except BaseException:
        os.rename(aside, target)
        raise
    os.rename(aside, new)


def _umask() -> int:
    """The process's umask (read by setting it, so set back at once)."""
    umask = os.umask(0)
    os.umask(umask)
    return umask
