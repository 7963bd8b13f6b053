"""The measuring harness: it alone holds the clock (as MLPerf LoadGen does).

A stage offers an untimed `prepare(frame)` and a timed `run(x)`; nothing inside a stage reads a
timer. Timing hygiene lives here: warm-up runs excluded, garbage collection off inside the timed
loop, device synchronisation before the clock is read, a deadline for budgets (checked during
the warm-up too). Beside each wall-clock sample it keeps the process's CPU time over the same
run (profiler.interference.CpuClock), read outside the wall clock's reads so it does not
lengthen them: a host stage that got less CPU than wall time was waiting for a core.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from profiler.interference import CpuClock

TIMER = "time.perf_counter_ns"
_PROGRESS_EVERY = 16  # samples between progress callbacks: keeps the loop's overhead tiny


class Stage(Protocol):
    """The narrow interface between what is measured and the harness."""

    def prepare(self, frame: int) -> Any:
        """Untimed: the input of one run for frame number `frame`."""
        ...

    def run(self, x: Any) -> Any:
        """Timed: the operation itself."""
        ...


@dataclass(frozen=True)
class Measurement:
    """Raw samples of one stage; statistics are computed from them on demand."""

    stage_id: str
    times_ns: npt.NDArray[np.int64]
    frames: npt.NDArray[np.int64]
    warmup: int
    requested: int
    #: Process CPU time per sample (all threads), read just outside the wall clock's reads;
    #: None for samples from before it was recorded (an older checkpoint).
    cpu_ns: npt.NDArray[np.int64] | None = None

    @property
    def n(self) -> int:
        return int(self.times_ns.size)

    @property
    def complete(self) -> bool:
        return self.n == self.requested


def _no_sync() -> None:
    return None


def measure(
    stage_id: str,
    stage: Stage,
    frames: Sequence[int],
    *,
    samples: int,
    warmup: int,
    sync: Callable[[], None] | None = None,
    deadline_ns: int | None = None,
    progress: Callable[[int], object] | None = None,
) -> Measurement:
    """Time `samples` runs of `stage`, cycling over `frames`, after `warmup` untimed runs.

    `sync` (None: nothing to wait for) is called after every run, before the clock is read.
    Once the clock passes `deadline_ns` it stops after the run in progress: during the timed
    runs keeping what it measured, during the warm-up (or before it) with no samples at all.
    """
    if samples < 1:
        raise ValueError("samples must be at least 1")
    if not frames:
        raise ValueError(f"stage {stage_id}: no frames to run on")
    sync = sync or _no_sync
    inputs = [stage.prepare(f) for f in frames]
    k = len(inputs)
    run, clock = stage.run, time.perf_counter_ns
    deadline = deadline_ns if deadline_ns is not None else np.iinfo(np.int64).max
    times = np.empty(samples, dtype=np.int64)
    cpu = CpuClock(samples)
    n = 0 if clock() > deadline else samples  # preparing may have used up the budget
    gc.collect()
    gc_was_enabled = gc.isenabled()
    gc.disable()
    try:
        for i in range(warmup if n else 0):
            run(inputs[i % k])
            sync()
            if clock() > deadline:
                n = 0
                break
        for i in range(n):
            x = inputs[i % k]
            cpu.start()
            t0 = clock()
            run(x)
            sync()
            t1 = clock()
            cpu.stop(i)
            times[i] = t1 - t0
            if t1 > deadline:
                n = i + 1
                break
            if progress is not None and i % _PROGRESS_EVERY == _PROGRESS_EVERY - 1:
                progress(_PROGRESS_EVERY)
    finally:
        if gc_was_enabled:
            gc.enable()
    if progress is not None:
        progress(n % _PROGRESS_EVERY if n == samples else 0)
    frame_ids = np.asarray(frames, dtype=np.int64)[np.arange(n) % k]
    return Measurement(
        stage_id, times[:n].copy(), frame_ids, warmup, samples, cpu.times_ns[:n].copy()
    )
