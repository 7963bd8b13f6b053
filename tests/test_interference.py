"""Interference as a measurement from a faked /proc (others' CPU on the watched CPUs while each
stage ran), CPU pinning, the rule that flags a stage and which attempt is kept."""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import pytest

from profiler import interference as itf
from profiler.interference import (
    CpuSpecError,
    Evidence,
    HostLoad,
    OthersMeter,
    host_load,
    interfered,
    keep_quieter,
    parse_cpus,
    pin_cpus,
    thread_settings,
)

HZ = 100
OWN = 4242


def _stat_line(name: str, busy: int, idle: int) -> str:
    # user nice system idle iowait irq softirq steal guest guest_nice (guest is in user)
    return f"{name} {busy} 0 0 {idle} 7 0 0 0 {busy} 0"


def _write_proc(
    root: Path, cpus: dict[int, tuple[int, int]], procs: dict[int, tuple[str, int]], on=None
):
    """`on`: pid -> the CPU it last ran on (field 39; default 0)."""
    proc = root / "proc"
    proc.mkdir(parents=True, exist_ok=True)
    lines = [_stat_line("cpu", sum(b for b, _ in cpus.values()), 0)]
    lines += [_stat_line(f"cpu{c}", b, i) for c, (b, i) in cpus.items()]
    (proc / "stat").write_text("\n".join([*lines, "intr 1 2 3", "ctxt 99"]) + "\n")
    (proc / "loadavg").write_text("0.50 0.40 0.30 2/300 999\n")
    for pid, (comm, ticks) in procs.items():
        (proc / str(pid)).mkdir(exist_ok=True)
        rest = " ".join(["S", "1", "1", "1", "0", "-1", "0", "0", "0", "0", "0"])
        tail = " ".join(["0"] * 20) + f" {(on or {}).get(pid, 0)} 0"  # fields 19-38, processor
        (proc / str(pid) / "stat").write_text(f"{pid} ({comm}) {rest} {ticks} 0 0 0 20 {tail}\n")
    (proc / "self").mkdir(exist_ok=True)


class _Window:
    """A fake 0.2 s window: the clock advances and /proc changes while `host_load` sleeps."""

    def __init__(self, root: Path, before: tuple, after: tuple) -> None:
        self.root, self.after, self.now = root, after, 100.0
        _write_proc(root, *before)

    def sleep(self, seconds: float) -> None:
        self.now += seconds
        _write_proc(self.root, *self.after)

    def clock(self) -> float:
        return self.now

    def load(self, cpus: list[int]) -> HostLoad:
        return host_load(
            root=self.root, pid=OWN, cpus=cpus, sleep=self.sleep, clock=self.clock, ticks_per_s=HZ
        )


def test_host_load_separates_own_and_others_busy_time(tmp_path) -> None:
    # 0.2 s at 100 Hz = 20 ticks per CPU. CPU 0: 20 busy ticks (us: 10, a (busy) loop: 10);
    # CPU 1: 4 busy; CPU 2 (not watched): fully busy.
    before = ({0: (100, 0), 1: (100, 0), 2: (0, 0)}, {OWN: ("python", 50), 7: ("a) b", 10)})
    after = ({0: (120, 0), 1: (104, 16), 2: (20, 0)}, {OWN: ("python", 60), 7: ("a) b", 24)})
    load = _Window(tmp_path, before, after).load([0, 1])
    assert load.loadavg_1m == 0.5 and load.cpus == (0, 1) and load.window_s == 0.2
    assert load.busy_cores == pytest.approx(1.2) and load.own_cores == pytest.approx(0.5)
    assert load.others_share == pytest.approx(0.35)
    assert load.top == ((7, "a) b", pytest.approx(0.7)),)
    assert load.to_dict()["top"] == [{"pid": 7, "comm": "a) b", "cores": 0.7}]


def test_host_load_ignores_processes_that_come_and_go(tmp_path) -> None:
    before = ({0: (0, 0)}, {OWN: ("python", 0), 8: ("gone", 5)})
    after = ({0: (2, 18)}, {OWN: ("python", 2), 9: ("new", 3)})
    load = _Window(tmp_path, before, after).load([0])
    assert load.others_share == 0.0 and load.top == ()


def test_busiest_processes_are_those_on_the_watched_cpus(tmp_path) -> None:
    before = ({0: (0, 20), 1: (0, 20)}, {OWN: ("python", 0), 7: ("here", 0), 8: ("there", 0)})
    after = ({0: (10, 30), 1: (20, 20)}, {OWN: ("python", 0), 7: ("here", 10), 8: ("there", 20)})
    window = _Window(tmp_path, before, after)
    window.after = (*after, {8: 1})  # pid 8 last ran on CPU 1, which is not watched
    load = window.load([0])
    assert [comm for _, comm, _ in load.top] == ["here"]


def test_host_load_reads_the_real_machine() -> None:
    load = host_load(window_s=0.01)
    assert 0.0 <= load.others_share <= 1.0 and set(load.cpus) == os.sched_getaffinity(0)


def test_harness_records_each_runs_cpu_time() -> None:
    from profiler.harness import Track, run_rounds

    class Stage:
        def prepare(self, frame: int) -> int:
            return frame

        def run(self, x: int) -> None:
            return None

    ticks = iter([100, 150, 1000, 1400])
    track = Track(Stage(), 1, 2)
    run_rounds({"s": track}, cpu_clock=lambda: next(ticks))
    assert track.cpu == [50, 400]


def test_thread_settings_name_every_thread_pool() -> None:
    settings = thread_settings("0-1")
    assert set(settings) == {"torch_intra_op", "torch_inter_op", "opencv", "affinity", "pinned"}
    assert settings["affinity"] == sorted(os.sched_getaffinity(0)) and settings["pinned"] == "0-1"


@pytest.mark.parametrize(
    ("spec", "cpus"),
    [("0-3", {0, 1, 2, 3}), ("1,3", {1, 3}), ("0-1, 5", {0, 1, 5}), ("2", {2})],
)
def test_cpu_lists_parse(spec, cpus) -> None:
    assert parse_cpus(spec, range(8)) == cpus


@pytest.mark.parametrize(
    ("spec", "needle"),
    [
        ("0-9", "no CPU 8, 9 on this machine (available to this process: 0-7)"),
        ("a", "expected CPU numbers"),
        ("1-", "expected CPU numbers"),
        ("", "expected CPU numbers"),
        ("3-1", "runs backwards"),
        ("-1", "expected CPU numbers"),
    ],
)
def test_bad_cpu_lists_are_refused(spec, needle) -> None:
    with pytest.raises(CpuSpecError, match=re.escape(needle)):
        parse_cpus(spec, range(8))


def test_pin_cpus_sets_every_threads_affinity(monkeypatch, tmp_path) -> None:
    (tmp_path / "proc/self/task/11").mkdir(parents=True)
    (tmp_path / "proc/self/task/12").mkdir()
    calls = []
    monkeypatch.setattr(itf.os, "sched_getaffinity", lambda _pid: {0, 1, 2, 3})
    monkeypatch.setattr(itf.os, "sched_setaffinity", lambda tid, cpus: calls.append((tid, cpus)))
    assert pin_cpus("1-2", root=tmp_path) == {1, 2}
    assert sorted(calls) == [(11, {1, 2}), (12, {1, 2})]
    with pytest.raises(CpuSpecError):
        pin_cpus("4", root=tmp_path)


def test_pin_cpus_on_this_machine_keeps_the_affinity_it_had() -> None:
    allowed = os.sched_getaffinity(0)
    spec = ",".join(map(str, sorted(allowed)))
    assert pin_cpus(spec) == allowed and os.sched_getaffinity(0) == allowed


def _evidence(cpu_per_wall=1.0, host=True, others=0.0, n=500, starved=0, wall_ms=1.0) -> Evidence:
    wall = np.full(n, int(wall_ms * 1_000_000), dtype=np.int64)
    cpu = (wall * cpu_per_wall).astype(np.int64)
    cpu[:starved] = wall[:starved] // 10
    return Evidence(wall, cpu, host, others, (0, 1))


def test_a_quiet_stage_is_not_flagged() -> None:
    e = _evidence()
    assert interfered(e) is None
    summary = e.summary()
    assert summary["interfered"] is None and summary["cpu_per_wall"] == 1.0
    assert summary["starved_share"] == 0.0 and summary["others_share"] == 0.0
    assert summary["n"] == 500 and summary["p50_ms"] == 1.0


def test_busy_neighbours_during_the_samples_flag_the_stage() -> None:
    reason = interfered(_evidence(others=0.3))
    assert reason == "other processes used 30% of CPUs 0-1 while its samples ran (limit 10%)"
    assert interfered(_evidence(others=itf.OTHERS_SHARE_MAX)) is None
    assert interfered(_evidence(others=0.3, host=False)) is not None  # a device stage too


def test_a_starved_tail_flags_a_host_stage_whose_median_is_fine() -> None:
    # 6 of 500 samples (1.2%) got a tenth of their wall time: enough to move the P99.
    reason = interfered(_evidence(starved=6))
    assert reason is not None and "1.2% of samples" in reason
    assert interfered(_evidence(starved=5)) is None  # 1%: at the limit
    assert interfered(_evidence(starved=6, host=False)) is None  # a device stage may wait


def test_cpu_time_well_below_wall_time_flags_a_host_stage() -> None:
    reason = interfered(_evidence(cpu_per_wall=0.7))
    assert reason == "process CPU time is 70% of wall time (minimum 80%)"
    assert interfered(_evidence(cpu_per_wall=2.5)) is None  # multi-threaded stage


def test_no_cpu_times_or_meter_leave_the_rules_without_evidence() -> None:
    e = Evidence(np.ones(4, dtype=np.int64), None, True, None, (0,))
    assert interfered(e) is None and e.summary()["cpu_per_wall"] is None


def test_one_attempt_is_kept_as_it_is() -> None:
    kept, record = keep_quieter([_evidence()])
    assert kept == 0 and record["remeasured"] is None and record["attempts"][0]["n"] == 500
    assert record["slowdown_p50"] is None and record["slowdown_p99"] is None


def test_the_quieter_attempt_is_kept_with_the_others_slowdown() -> None:
    noisy, quiet = _evidence(others=0.5, wall_ms=2.8), _evidence(others=0.02)
    kept, record = keep_quieter([noisy, quiet])
    assert kept == 1 and record["others_share"] == 0.02 and record["interfered"] is None
    assert record["remeasured"] is not None and "50%" in record["remeasured"]
    assert record["slowdown_p50"] == pytest.approx(2.8) and record["slowdown_p99"] == pytest.approx(
        2.8
    )
    # Measured again and worse: the first, quieter attempt stays.
    kept, record = keep_quieter([_evidence(others=0.2), _evidence(others=0.6, wall_ms=3.0)])
    assert kept == 0 and record["interfered"] is not None and record["slowdown_p99"] == 3.0


class _Machine:
    """A fake /proc/stat and clocks for OthersMeter: time moves, CPUs and this process burn
    ticks as told."""

    def __init__(self, root: Path) -> None:
        self.root, self.now, self.own, self.busy = root, 0, 0, {0: 0, 1: 0}
        self.write()

    def write(self) -> None:
        _write_proc(self.root, {c: (b, 0) for c, b in self.busy.items()}, {})

    def advance(self, ms: int, *, own_ms: int, others_ms: dict[int, int]) -> None:
        """`ms` pass; this process uses `own_ms` of CPU (on CPU 0), others what they use."""
        self.now += ms * 1_000_000
        self.own += own_ms * 1_000_000
        self.busy[0] += own_ms // 10
        for cpu, used in others_ms.items():
            self.busy[cpu] += used // 10
        self.write()

    def meter(self, cpus: list[int]) -> OthersMeter:
        return OthersMeter(
            cpus, root=self.root, clock=lambda: self.now, own_cpu=lambda: self.own, ticks_per_s=HZ
        )


def test_others_cpu_is_attributed_to_the_stages_that_ran(tmp_path) -> None:
    machine = _Machine(tmp_path)
    meter = machine.meter([0, 1])
    # Round 1 (100 ms): a and b ran 50 ms each, a hog used one CPU throughout.
    meter.add("a", 50_000_000)
    meter.add("b", 50_000_000)
    machine.advance(100, own_ms=100, others_ms={1: 100})
    meter.tick()
    # Round 2 (100 ms, quiet): only a ran.
    meter.add("a", 100_000_000)
    machine.advance(100, own_ms=100, others_ms={})
    meter.tick()
    assert meter.share("b") == pytest.approx(0.5)  # one of two CPUs, all the time it ran
    assert meter.share("a") == pytest.approx(0.5 * 50 / 150)  # a third of its time was busy
    assert meter.share("never") is None
    assert meter.totals("b") == (pytest.approx(50e6), 50_000_000)


def test_a_hog_on_an_unwatched_cpu_does_not_count(tmp_path) -> None:
    machine = _Machine(tmp_path)
    meter = machine.meter([0])
    meter.add("a", 100_000_000)
    machine.advance(100, own_ms=100, others_ms={1: 100})
    meter.tick()
    assert meter.share("a") == 0.0


def test_short_intervals_wait_for_the_next_reading(tmp_path) -> None:
    machine = _Machine(tmp_path)
    meter = machine.meter([0, 1])
    meter.add("a", 5_000_000)
    machine.advance(5, own_ms=5, others_ms={1: 0})
    meter.tick()  # under METER_EVERY_NS: nothing read yet
    assert meter.share("a") is None
    meter.tick(force=True)
    assert meter.share("a") == 0.0


def test_the_meter_reads_the_real_machine() -> None:
    meter = OthersMeter()
    meter.add("a", 1_000)
    meter.tick(force=True)
    assert 0.0 <= meter.share("a") <= 1.0


def test_pinned_restores_the_affinity_it_found(monkeypatch, tmp_path) -> None:
    (tmp_path / "proc/self/task/11").mkdir(parents=True)
    affinity = {11: frozenset({0, 1, 2, 3})}
    monkeypatch.setattr(itf.os, "sched_getaffinity", lambda _pid: affinity[11])
    monkeypatch.setattr(itf.os, "sched_setaffinity", lambda tid, cpus: affinity.update({tid: cpus}))
    with itf.pinned("2-3", root=tmp_path) as cpus:
        assert cpus == {2, 3} and affinity[11] == {2, 3}
    assert affinity[11] == {0, 1, 2, 3}
    with itf.pinned(None, root=tmp_path) as cpus:
        assert cpus == {0, 1, 2, 3}
