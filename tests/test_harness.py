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


# --- rounds -------------------------------------------------------------------------------


class Logged:
    """A stage that logs every run into a shared list."""

    def __init__(self, name: str, log: list[tuple[str, int]]) -> None:
        self.name, self.log = name, log

    def prepare(self, frame: int) -> int:
        return frame

    def run(self, x: int) -> int:
        self.log.append((self.name, x))
        return x * 100


def test_rounds_run_every_stage_once_each_in_a_shuffled_order():
    from profiler.harness import Track, run_rounds

    log: list[tuple[str, int]] = []
    tracks = {name: Track(Logged(name, log), frames=3, target=20) for name in "abcd"}
    assert run_rounds(tracks, rng=np.random.default_rng(0))
    rounds = [log[i : i + 4] for i in range(0, len(log), 4)]
    assert len(rounds) == 20
    assert all(sorted(name for name, _ in r) == list("abcd") for r in rounds)
    assert len({tuple(name for name, _ in r) for r in rounds}) > 1  # the order changes
    for name, t in tracks.items():
        assert t.n == 20 and t.rounds == list(range(20))
        assert [x for n, x in log if n == name] == [j % 3 for j in range(20)]  # next frame


def test_a_stage_stops_at_a_check_and_the_others_go_on():
    from profiler.harness import Track, run_rounds

    log: list[tuple[str, int]] = []
    tracks = {name: Track(Logged(name, log), frames=2, target=40) for name in "ab"}
    asked: list[tuple[str, int]] = []

    def stop(sid: str, track: Track) -> bool:
        asked.append((sid, track.n))
        return sid == "a"

    assert run_rounds(tracks, checks=(10, 20), stop=stop)
    assert tracks["a"].n == 10 and tracks["a"].finished
    assert tracks["b"].n == 40 and sorted(asked) == [("a", 10), ("b", 10), ("b", 20)]


def test_observe_sees_every_output_outside_the_clock_and_after_round_runs_between_rounds():
    from profiler.harness import Track, run_rounds

    seen: list[tuple[str, int, int]] = []
    rounds: list[int] = []
    tracks = {"a": Track(Logged("a", []), frames=2, target=3)}
    run_rounds(
        tracks,
        observe=lambda sid, frame, out, wall: seen.append((sid, frame, out)),
        after_round=lambda: rounds.append(len(seen)),
    )
    assert seen == [("a", 0, 0), ("a", 1, 100), ("a", 0, 0)] and rounds == [1, 2, 3]


def test_a_resumed_track_continues_its_frame_cycle():
    from profiler.harness import Track, run_rounds

    log: list[tuple[str, int]] = []
    track = Track(Logged("a", log), frames=3, target=5, times=[1, 1], cpu=[1, 1], rounds=[0, 1])
    run_rounds({"a": track}, first_round=2)
    assert [x for _, x in log] == [2, 0, 1] and track.rounds == [0, 1, 2, 3, 4]


def test_the_deadline_stops_the_rounds_after_the_run_in_progress():
    from profiler.harness import Track, run_rounds

    now = [0]

    def clock() -> int:
        now[0] += 1_000
        return now[0]

    tracks = {n: Track(Logged(n, []), frames=1, target=100) for n in "ab"}
    assert not run_rounds(tracks, deadline_ns=10_000, clock=clock)
    assert 1 <= sum(t.n for t in tracks.values()) < 200


def test_run_for_runs_at_least_the_runs_and_the_time():
    from profiler.harness import run_for

    log: list[tuple[str, int]] = []
    runs, elapsed = run_for(Logged("a", log), 2, min_s=0.0, min_runs=5)
    assert runs == 5 == len(log) and elapsed >= 0
    runs, elapsed = run_for(Recorder(sleep_s=0.002), 1, min_s=0.01, min_runs=1)
    assert elapsed >= 10_000_000 and runs >= 2
