"""What every hostile-input test asserts: the exit code, one line on stderr (besides
warnings printed before it) that starts with the command's prefix and says what is wrong,
and no file of the output folder changed."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import pytest

from formats.digest import file_sha256


def digests(folder: Path) -> dict[str, str]:
    """Every file under `folder` (symlinks by their target path) and its SHA-256."""
    found = {}
    for path in sorted(folder.rglob("*")):
        if path.is_symlink():
            found[str(path)] = "-> " + os.readlink(path)
        elif path.is_file():
            found[str(path)] = file_sha256(path)
    return found


def assert_refused(
    code: int,
    err: str,
    *,
    prog: str,
    needle: str,
    folder: Path,
    before: dict[str, str],
    expected_code: int = 2,
) -> None:
    lines = [line for line in err.strip().splitlines() if ": warning: " not in line]
    assert code == expected_code, err
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"{prog}: "), lines
    assert needle in lines[0], lines
    assert digests(folder) == before


def run_main(main, argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:  # type: ignore[no-untyped-def]
    """A command's main in this process, SystemExit taken as its exit code: (code, stderr)."""
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 2
    return code, capsys.readouterr().err


def interrupt(*args: object, **kwargs: object) -> None:
    """Stands in for a command's work: the user pressed Ctrl-C."""
    raise KeyboardInterrupt


def terminate(*args: object, **kwargs: object) -> None:
    """Stands in for a command's work: the process gets SIGTERM (`kill`, a scheduler), and
    the command's own handler turns it into an exception here."""
    os.kill(os.getpid(), signal.SIGTERM)
    time.sleep(30)  # the handler raises first
    raise AssertionError("SIGTERM was not handled")


STOPS = pytest.mark.parametrize(
    ("stop", "code"), [(interrupt, 130), (terminate, 143)], ids=["ctrl-c", "sigterm"]
)
"""A command's work stopped by Ctrl-C (exit 130) or SIGTERM (exit 143)."""


def assert_stopped(  # type: ignore[no-untyped-def]
    main,
    argv: list[str],
    capsys: pytest.CaptureFixture[str],
    *,
    prog: str,
    needle: str,
    folder: Path,
    code: int,
) -> None:
    """Run a command whose work is stopped (`STOPS`): its exit code, the one line saying what
    was kept, and no file of `folder` changed."""
    before = digests(folder)
    exit_code, err = run_main(main, argv, capsys)
    assert_refused(
        exit_code, err, prog=f"{prog}: interrupted", needle=needle, folder=folder,
        before=before, expected_code=code,
    )  # fmt: skip
