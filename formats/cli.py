"""Conventions every command line of the toolkit shares (turbo-profile, turbo-curves,
turbo-eval), in one wrapper, `run_command`: argument errors and bad input are one line and
exit 2; Ctrl-C exits 130 and SIGTERM 143 (128 + the signal, as shells report them), each
with one line saying what was kept."""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from collections.abc import Callable
from typing import NoReturn

from formats.errors import FormatError
from formats.extras import MissingExtraError

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130
"""128 + SIGINT, as shells report a command stopped by Ctrl-C."""
EXIT_TERMINATED = 143
"""128 + SIGTERM, as shells report a command stopped by `kill` (or a scheduler)."""


class OneLineParser(argparse.ArgumentParser):
    """argparse with the one-line error the toolkit promises (no usage dump); subparsers
    made with `parser_class=OneLineParser` keep it."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog.split()[0]}: error: {message}\n")


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the program is, so that it unwinds as Ctrl-C does: temporary
    files are removed, checkpoints and finished shards kept."""


def _terminate(signum: int, frame: object) -> NoReturn:
    raise Terminated


def one_line(message: object) -> str:
    """An error's message on one line (file names and values may hold newlines)."""
    return " ".join(str(message).split())


def os_error(exc: OSError) -> str:
    """An OSError on one line: the file, and what went wrong."""
    what = exc.strerror or one_line(exc) or type(exc).__name__
    return one_line(f"{exc.filename}: {what}" if exc.filename else what)


def _hold_signals() -> None:
    """Ignore Ctrl-C and SIGTERM from here on (the command's work is over)."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)


def run_command(
    prog: str,
    body: Callable[[], int],
    *,
    kept: Callable[[], str],
    errors: tuple[type[Exception], ...] = (),
    final: bool = False,
) -> int:
    """Run a command's `body` (argument parsing included) under the toolkit's conventions,
    and return its exit code.

    Bad input (FormatError, a missing extra, `errors`, an OSError) prints `prog: error: ...`
    on one line and returns 2; Ctrl-C, and SIGTERM (raised as `Terminated`), print
    `prog: interrupted: ` and `kept()` (what is there now, in words) and return 130 or 143; a
    closed stdout (piped into `head`) returns 1 quietly. `final`: the process ends with the
    command (its console script): from the moment the body is done a further Ctrl-C or
    SIGTERM is ignored, so a command that finished is never killed while it exits.
    """
    main_thread = threading.current_thread() is threading.main_thread()
    if main_thread:
        previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
        signal.signal(signal.SIGTERM, _terminate)
    try:
        try:
            return body()
        except (FormatError, MissingExtraError, *errors) as exc:  # type: ignore[misc]
            print(f"{prog}: error: {one_line(exc)}", file=sys.stderr)
            return EXIT_USAGE
        except KeyboardInterrupt as exc:
            if main_thread:
                _hold_signals()  # a second Ctrl-C must not cut the line short
            print(f"{prog}: interrupted: {kept()}", file=sys.stderr)
            return EXIT_TERMINATED if isinstance(exc, Terminated) else EXIT_INTERRUPTED
        except BrokenPipeError:  # e.g. piped into head: stop quietly, as cat does
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            return 1
        except OSError as exc:
            print(f"{prog}: error: {os_error(exc)}", file=sys.stderr)
            return EXIT_USAGE
    finally:
        if main_thread and final:
            _hold_signals()
        elif main_thread:  # called in-process (tests, notebooks): as it found them
            for sig, handler in previous.items():
                if handler is not None:  # None: set outside Python, nothing to restore
                    signal.signal(sig, handler)
