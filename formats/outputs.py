"""Rules every command applies to its outputs before writing: an output is never one of its
inputs (by path or by file identity, so symlinks and hard links count), an output folder
never holds one, no output lies inside a vehicle's state folder (formats.state: only `fetch`
writes there), and one writer at a time holds an output (an advisory lock beside it)."""

from __future__ import annotations

import contextlib
import fcntl
import os
import time
from collections.abc import Iterable, Iterator
from pathlib import Path

from formats.errors import FormatError
from formats.state import refuse_state_folder

LOCK_POLL_S = 0.05
"""How often a writer that waits for a lock (`output_lock(..., wait_s=...)`) tries again."""


def same_file(a: str | Path, b: str | Path) -> bool:
    """Whether two paths name one file: the same resolved path, or the same device and inode."""
    if Path(a).resolve() == Path(b).resolve():
        return True
    try:
        sa, sb = os.stat(a), os.stat(b)
    except OSError:  # one does not exist (yet): only the resolved paths could tell
        return False
    return (sa.st_dev, sa.st_ino) == (sb.st_dev, sb.st_ino)


def refuse_overwriting_inputs(
    outputs: Iterable[str | Path], inputs: Iterable[str | Path | None]
) -> None:
    """FormatError if any output (sidecars included) is the same file as any input, or lies
    inside a vehicle's state folder."""
    given = [Path(i) for i in inputs if i is not None]
    for out in outputs:
        refuse_state_folder(out)
        for source in given:
            if same_file(out, source):
                raise FormatError(
                    f"{out}: this output is the input {source}; refusing to overwrite it"
                )


def refuse_replacing_inputs(directory: str | Path, inputs: Iterable[str | Path | None]) -> None:
    """FormatError if the output folder `directory`, to be replaced whole, is or holds any
    input: by path, or by file identity for the files it holds now (symlinks and hard links
    count). Call it once the folder is known to be one the command may replace: it reads
    every file name under it."""
    folder = Path(directory)
    given = [Path(i) for i in inputs if i is not None]
    for source in given:
        if source.resolve().is_relative_to(folder.resolve()):
            raise FormatError(
                f"{folder}: this output folder holds the input {source}; refusing to replace it"
            )
    if folder.is_dir():
        refuse_overwriting_inputs([p for p in folder.rglob("*") if p.is_file()], given)


def lock_path(path: str | Path) -> Path:
    """The advisory lock of `x` is `.x.lock`, beside it."""
    p = Path(path)
    return p.with_name(f".{p.name}.lock")


@contextlib.contextmanager
def output_lock(path: str | Path, wait_s: float = 0.0) -> Iterator[Path]:
    """Hold the advisory lock of output `path` for the block; FormatError if another process
    holds it for longer than `wait_s` seconds (default: refused at once). The lock file is
    removed on release (while still locked; a waiter that opened the removed file notices and
    retries on the new one), and so are the folders it had to create when nothing was written
    into them."""
    lock = lock_path(path)
    created: list[Path] = []
    deadline = time.monotonic() + wait_s
    while True:
        # (again on each try: the holder before us may have removed a folder it had created)
        missing = [f for f in (lock.parent, *lock.parent.parents) if not f.exists()]
        lock.parent.mkdir(parents=True, exist_ok=True)
        created += [f for f in missing if f not in created]
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            if time.monotonic() < deadline:
                time.sleep(LOCK_POLL_S)
                continue
            waited = f", waited {wait_s:g} s" if wait_s > 0 else ""
            raise FormatError(
                f"{path}: another process is writing it (lock {lock}{waited}); "
                "wait for it to finish"
            ) from None
        try:
            if os.fstat(fd).st_ino == os.stat(lock).st_ino:
                break
        except FileNotFoundError:
            pass
        os.close(fd)  # the holder before us removed this file: lock the new one
    try:
        yield lock
    finally:
        with contextlib.suppress(FileNotFoundError):
            lock.unlink()
        os.close(fd)
        for folder in sorted(created, key=lambda f: len(f.parts), reverse=True):
            with contextlib.suppress(OSError):  # not empty: something was written
                folder.rmdir()
