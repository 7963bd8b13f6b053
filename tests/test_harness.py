"""The harness: warm-up excluded, frames cycled, GC off while timing, deadlines honoured."""

from __future__ import annotations

import gc
import time

import numpy as np
import pytest

from profiler.harness import measure


class Recorder:
    """A stage that records what the harness did with it."""

    def __init__(self, sleep_s: float = 0.0) -> None:
        self.prepared: list[int] = []
        self.ran: list[int] = []
        self.gc_during_run: list[bool] = []
        self.sleep_s = sleep_s

    def prepare(self, frame: int) -> int:
        self.prepared.append(frame)
        return frame * 10

    def run(self, x: int) -> None:
        self.ran.append(x)
        self.gc_during_run.append(gc.isenabled())
        if self.sleep_s:
            time.sleep(self.sleep_s)


def test_warmup_runs_are_not_samples_and_frames_cycle():
    stage = Recorder()
    m = measure("s", stage, [0, 1, 2], samples=7, warmup=2)
    assert stage.prepared == [0, 1, 2]  # prepared once per frame, untimed
    assert len(stage.ran) == 2 + 7
    assert m.n == 7 and m.complete and m.warmup == 2
    assert m.frames.tolist() == [0, 1, 2, 0, 1, 2, 0]
    assert (m.times_ns >= 0).all() and m.times_ns.dtype == np.int64


def test_gc_is_off_inside_the_timed_loop_and_restored():
    stage = Recorder()
    assert gc.isenabled()
    measure("s", stage, [0], samples=3, warmup=1)
    assert stage.gc_during_run == [False] * 4
    assert gc.isenabled()


def test_times_measure_the_run():
    m = measure("sleep", Recorder(sleep_s=0.002), [0], samples=5, warmup=0)
    assert (m.times_ns >= 2_000_000).all()


def test_sync_is_called_before_each_clock_read():
    calls: list[int] = []
    measure("s", Recorder(), [0], samples=4, warmup=1, sync=lambda: calls.append(1))
    assert len(calls) == 5


def test_deadline_stops_cleanly_with_what_was_measured():
    deadline = time.perf_counter_ns() + 20_000_000
    m = measure("s", Recorder(sleep_s=0.005), [0], samples=1000, warmup=0, deadline_ns=deadline)
    assert 1 <= m.n < 1000
    assert not m.complete


def test_progress_reports_every_sample():
    seen: list[int] = []
    measure("s", Recorder(), [0], samples=50, warmup=3, progress=seen.append)
    assert sum(seen) == 50


@pytest.mark.parametrize(("samples", "frames"), [(0, [0]), (3, [])])
def test_bad_arguments(samples, frames):
    with pytest.raises(ValueError):
        measure("s", Recorder(), frames, samples=samples, warmup=0)
