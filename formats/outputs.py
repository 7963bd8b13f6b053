"""Rules every command applies to its outputs before writing: an output is never one of its
inputs (by file identity, so symlinks and hard links count) nor another of its outputs, an
output folder never holds one, no output lies inside a vehicle's state folder (formats.state:
only `fetch` writes there), and one writer at a time holds an output (an advisory lock beside
it)."""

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


def _stat(path: str | Path) -> os.stat_result | None:
    """The file `path` names (through symlinks); None if there is none."""
    try:
        return os.stat(path)
    except (OSError, ValueError):  # ValueError: a NUL in the name
        return None


def _identity(path: str | Path) -> tuple[int, int] | None:
    """(device, inode) of the file `path` names; None if there is none."""
    st = _stat(path)
    return None if st is None else (st.st_dev, st.st_ino)


def refuse_overwriting_inputs(
    outputs: Iterable[str | Path], inputs: Iterable[str | Path | None]
) -> None:
    """FormatError if an output (sidecars included) is the same file as an input (by file
    identity, so symlinks and hard links count), two outputs are one file, or an output lies
    inside a vehicle's state folder. The one rule of every command that writes an artifact:
    `inputs` lists every file the command reads (a dataset's images, a folder's scene files,
    a shard's tables), not only those named."""
    outs = [Path(o) for o in outputs]
    for i, out in enumerate(outs):
        refuse_state_folder(out)
        for other in outs[:i]:
            if same_file(out, other):
                raise FormatError(
                    f"{out}: this output is also the output {other}; give each its own"
                )
    # `new/../x` names x once written (the writer makes `new`), though the kernel says no
    # such file yet: the resolved path tells.
    existing = {key: out for out in outs if (key := _identity(out) or _identity(out.resolve()))}
    if not existing:  # a path with no file yet is no input's (an input is there to be read)
        return
    for source in inputs:
        key = _identity(source) if source is not None else None
        hit = existing.get(key) if key is not None else None
        if hit is not None:
            raise FormatError(f"{hit}: this output is the input {source}; refusing to overwrite it")


def _state(path: Path) -> tuple[int, int, int, int] | None:
    """The file at `path` and its version (another file, or rewritten, differs)."""
    st = _stat(path)
    return None if st is None else (st.st_dev, st.st_ino, st.st_mtime_ns, st.st_size)


class Written:
    """Which of a command's outputs it has written since it started (an atomic write renames
    a new file into place, so the file there changes): what an interrupted command says it
    kept."""

    def __init__(self, paths: Iterable[str | Path]) -> None:
        self._before = {Path(p): _state(Path(p)) for p in paths}

    def since(self) -> list[Path]:
        """The outputs whose file is another one than at the start, in the given order."""
        return [p for p, before in self._before.items() if (now := _state(p)) and now != before]

    def sentence(self) -> str:
        """`X and Y were written in full`, or `nothing was written`."""
        done = [str(p) for p in self.since()]
        if not done:
            return "nothing was written"
        return f"{' and '.join(done)} {'was' if len(done) == 1 else 'were'} written in full"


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
