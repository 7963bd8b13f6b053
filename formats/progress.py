"""The one progress display of every command: a tqdm bar on a terminal; in a log (stderr not
a terminal) a line at the first unit of work done, then at most one every LOG_EVERY_S seconds,
and one when the work ends, each with tqdm's count, rate and ETA. Nothing is printed before
any work is done, so input refused at the start stays a one-line error. tqdm is imported on
first use (the `profile` extra), so importing this module stays cheap.
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Callable, Iterator
from typing import IO, Any, Protocol

LOG_EVERY_S = 10.0
"""Seconds between progress lines in a log."""


class Progress(Protocol):
    """What work reports to: tqdm's own interface, which the log lines share."""

    total: float | None
    n: float

    def update(self, n: float | None = 1) -> bool | None: ...

    def set_description(self, desc: str | None = None, refresh: bool = True) -> None: ...

    def refresh(self) -> None: ...

    def close(self) -> None: ...


class LogLines:
    """Progress as lines for a log; `clock` is injectable for tests."""

    def __init__(
        self,
        total: float | None,
        desc: str,
        unit: str,
        file: IO[str],
        every_s: float = LOG_EVERY_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.total, self.desc, self.unit = total, desc, unit
        self.n: float = 0
        self.file, self.every_s, self.clock = file, every_s, clock
        self.start = self.last = clock()
        self.shown: float | None = None

    def update(self, n: float | None = 1) -> bool | None:
        self.n += 1 if n is None else n
        if self.shown is None or self.clock() - self.last >= self.every_s:
            self._line()
        return None

    def set_description(self, desc: str | None = None, refresh: bool = True) -> None:
        self.desc = desc or ""

    def refresh(self) -> None:
        """tqdm redraws here (after `total` changed); a log waits for the next line."""

    def close(self) -> None:
        if self.n and self.shown != self.n:
            self._line()

    def _line(self) -> None:
        from tqdm import tqdm

        now = self.clock()
        meter = tqdm.format_meter(
            self.n, self.total, now - self.start, ncols=0, prefix=self.desc, unit=self.unit
        )
        print(meter.strip(), file=self.file, flush=True)
        self.last, self.shown = now, self.n


class _Off:
    """No display (`--quiet`), same interface."""

    total: float | None = None
    n: float = 0

    def update(self, n: float | None = 1) -> bool | None:
        self.n += 1 if n is None else n
        return None

    def set_description(self, desc: str | None = None, refresh: bool = True) -> None:
        return None

    def refresh(self) -> None:
        return None

    def close(self) -> None:
        return None


@contextlib.contextmanager
def progress(
    total: float | None = None,
    *,
    desc: str = "",
    unit: str = "it",
    enabled: bool = True,
    file: IO[str] | None = None,
) -> Iterator[Progress]:
    """A progress display on `file` (default stderr) for the `with` block; `total` may be
    unknown (None) and grow (`grow`)."""
    stream = file if file is not None else sys.stderr
    display: Any
    if not enabled:
        display = _Off()
    elif stream.isatty():
        from tqdm import tqdm

        display = tqdm(
            total=total, desc=desc, unit=unit, file=stream, dynamic_ncols=True, leave=False
        )
    else:
        display = LogLines(total, desc, unit, stream)
    try:
        yield display
    except BaseException:  # the error says what happened: no last progress line before it
        if not isinstance(display, LogLines):
            display.close()
        raise
    display.close()


def grow(display: Progress, n: float) -> None:
    """More work than planned (a stage measured again, a shard's frames once known): the
    total grows with it, so the count and the ETA stay true."""
    display.total = (display.total or 0) + n
    display.refresh()
