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


def test_sync_comes_before_the_clock_is_read(monkeypatch):
    """A fake clock that only moves when the device is waited for: if the harness read the
    clock before syncing, every sample would be 0 ns."""
    events: list[str] = []
    now = [0]

    class Device:
        def prepare(self, frame: int) -> int:
            return frame

        def run(self, x: int) -> None:
            events.append("run")  # asynchronous: returns before the device is done

    def sync() -> None:
        events.append("sync")
        now[0] += 5_000  # the device finishes its queued work

    def clock() -> int:
        events.append("clock")
        return now[0]

    monkeypatch.setattr(time, "perf_counter_ns", clock)
    m = measure("s", Device(), [0], samples=3, warmup=2, sync=sync)
    assert m.times_ns.tolist() == [5_000] * 3
    assert events[-12:] == ["clock", "run", "sync", "clock"] * 3  # the timed runs
    for i, event in enumerate(events):
        if event == "run":
            assert events[i + 1] == "sync"  # warm-up runs are waited for too


def test_budget_running_out_in_the_warmup_gives_no_samples():
    stage = Recorder(sleep_s=0.005)
    deadline = time.perf_counter_ns() + 20_000_000
    m = measure("s", stage, [0], samples=10, warmup=1000, deadline_ns=deadline)
    assert m.n == 0 and not m.complete and m.times_ns.size == m.frames.size == 0
    assert len(stage.ran) < 1000  # it stopped inside the warm-up


def test_a_deadline_passed_before_the_stage_starts_runs_nothing():
    stage = Recorder()
    m = measure("s", stage, [0, 1], samples=5, warmup=3, deadline_ns=time.perf_counter_ns() - 1)
    assert m.n == 0 and stage.ran == []
    assert stage.prepared == [0, 1]
