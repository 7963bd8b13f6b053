"""Interference evidence from a faked /proc, CPU pinning, and the rule that flags a stage."""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import pytest

from profiler import interference as itf
from profiler.interference import (
    CpuClock,
    CpuSpecError,
    Evidence,
    HostLoad,
    host_load,
    interfered,
    parse_cpus,
    pin_cpus,
    thread_settings,
)

HZ = 100
OWN = 4242


def _stat_line(name: str, busy: int, idle: int) -> str:
    # user nice system idle iowait irq softirq steal guest guest_nice (guest is in user)
    return f"{name} {busy} 0 0 {idle} 7 0 0 0 {busy} 0"


def _write_proc(root: Path, cpus: dict[int, tuple[int, int]], procs: dict[int, tuple[str, int]]):
    proc = root / "proc"
    proc.mkdir(parents=True, exist_ok=True)
    lines = [_stat_line("cpu", sum(b for b, _ in cpus.values()), 0)]
    lines += [_stat_line(f"cpu{c}", b, i) for c, (b, i) in cpus.items()]
    (proc / "stat").write_text("\n".join([*lines, "intr 1 2 3", "ctxt 99"]) + "\n")
    (proc / "loadavg").write_text("0.50 0.40 0.30 2/300 999\n")
    for pid, (comm, ticks) in procs.items():
        (proc / str(pid)).mkdir(exist_ok=True)
        rest = " ".join(["S", "1", "1", "1", "0", "-1", "0", "0", "0", "0", "0"])
        (proc / str(pid) / "stat").write_text(f"{pid} ({comm}) {rest} {ticks} 0 0 0 20 0\n")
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


def test_host_load_reads_the_real_machine() -> None:
    load = host_load(window_s=0.01)
    assert 0.0 <= load.others_share <= 1.0 and set(load.cpus) == os.sched_getaffinity(0)


def test_cpu_clock_records_each_runs_cpu_time() -> None:
    ticks = iter([100, 150, 1000, 1400])
    clock = CpuClock(3, clock=lambda: next(ticks))
    for i in range(2):
        clock.start()
        clock.stop(i)
    assert clock.times_ns.tolist() == [50, 400, 0]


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


def _load(share: float = 0.0, loadavg: float = 0.5, top=()) -> HostLoad:
    return HostLoad(loadavg, 0.2, (0, 1), 1.0 + 2 * share, 1.0, share, top)


def _evidence(cpu_per_wall=1.0, host=True, before=None, after=None, n=500, starved=0) -> Evidence:
    wall = np.full(n, 1_000_000, dtype=np.int64)
    cpu = (wall * cpu_per_wall).astype(np.int64)
    cpu[:starved] = wall[:starved] // 10
    return Evidence(wall, cpu, host, before or _load(), after or _load(), cpus_online=2)


def test_a_quiet_stage_is_not_flagged() -> None:
    e = _evidence()
    assert interfered(e) is None
    summary = e.summary()
    assert summary["interfered"] is None and summary["cpu_per_wall"] == 1.0
    assert summary["starved_share"] == 0.0 and summary["before"]["others_share"] == 0.0


def test_busy_neighbours_flag_the_stage() -> None:
    top = ((7, "stress", 0.6),)
    reason = interfered(_evidence(after=_load(share=0.3, top=top)))
    assert reason is not None and "30%" in reason and "after" in reason and "stress" in reason
    assert interfered(_evidence(before=_load(share=itf.OTHERS_SHARE_MAX))) is None


def test_a_load_above_the_cpus_flags_the_stage() -> None:
    reason = interfered(_evidence(before=_load(loadavg=2.5)))
    assert reason == "load average 2.50 above the 2 online CPUs"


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


def test_no_cpu_times_leaves_only_the_host_rules() -> None:
    e = Evidence(np.ones(4, dtype=np.int64), None, True, _load(), _load(), 2)
    assert interfered(e) is None and e.summary()["cpu_per_wall"] is None


def _watch(loads: list[HostLoad]):
    runs: list[int] = []
    readings = iter(loads)

    def measure_once() -> int:
        runs.append(len(runs))
        return len(runs)

    def samples(_result: int):
        wall = np.full(10, 1000, dtype=np.int64)
        return wall, wall.copy()

    result = itf.watched(
        measure_once, samples, host=True, load=lambda: next(readings), cpus_online=2
    )
    return result, runs


def test_a_quiet_stage_is_measured_once() -> None:
    w, runs = _watch([_load(), _load()])
    assert runs == [0] and w.result == 1 and w.remeasured is None and w.interfered is None
    assert w.summary()["remeasured"] is None and w.summary()["host"] is True


def test_an_interfered_stage_is_measured_again_and_the_second_kept() -> None:
    w, runs = _watch([_load(share=0.5), _load(), _load(), _load()])
    assert runs == [0, 1] and w.result == 2 and w.interfered is None
    assert w.remeasured is not None and "50%" in w.remeasured


def test_a_stage_interfered_twice_is_flagged() -> None:
    w, runs = _watch([_load(loadavg=9), _load(), _load(), _load(share=0.9)])
    assert runs == [0, 1] and w.result == 2
    assert w.remeasured is not None and "load average" in w.remeasured
    assert w.interfered is not None and "90%" in w.interfered
    assert w.summary()["interfered"] == w.interfered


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
