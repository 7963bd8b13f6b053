"""Interference as a measurement: how much CPU other work took while a stage ran, and CPU
pinning.

Contention inflates a stage's tail without moving its median much, so a profile keeps the
evidence beside the samples: the process's CPU time per sample (a host stage that got less CPU
than wall time was waiting for a core) and, through `OthersMeter`, the CPU other processes
used on the CPUs this run may use while each stage's samples ran (read from `/proc/stat`
between rounds and shared among the stages that ran in between by their wall time). A stage
over the thresholds below is measured once more and the quieter attempt kept
(`keep_quieter`), with the other's slowdown against it. The busiest other processes and the
load average before and after measuring are kept as context.

All `/proc` reads go through a root directory so tests can fake a machine.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

#: Other processes may use at most this share of the watched CPUs while a stage's samples run.
OTHERS_SHARE_MAX = 0.10
#: A host-stage sample whose process CPU time is below this share of its wall time waited for
#: a core (single- and multi-threaded stages alike use at least one core while they run).
STARVED_CPU_PER_WALL = 0.5
#: More starved samples than this share can move the P99 (1% of the samples lie above it).
STARVED_SAMPLES_MAX = 0.01
#: The stage's total process CPU time may fall at most this far below its total wall time.
CPU_PER_WALL_MIN = 0.8
#: How long `host_load` watches `/proc` (short: it runs before and after measuring).
WINDOW_S = 0.2
#: `OthersMeter` reads `/proc/stat` at most this often (the kernel counts CPU time in ticks of
#: 10 ms; shorter intervals would only add reads).
METER_EVERY_NS = 20_000_000
#: Busiest other processes kept as evidence.
TOP_PROCESSES = 3


@dataclass(frozen=True)
class HostLoad:
    """The CPUs' business over a short window, seen from this process."""

    loadavg_1m: float
    window_s: float
    #: The CPUs watched: this process's affinity.
    cpus: tuple[int, ...]
    #: Cores' worth of CPU used on those CPUs by everything, and by this process.
    busy_cores: float
    own_cores: float
    #: Other work's share of the watched CPUs, 0..1: (busy - own) / len(cpus).
    others_share: float
    #: The busiest other processes that last ran on a watched CPU: (pid, command, cores).
    top: tuple[tuple[int, str, float], ...]

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["top"] = [{"pid": p, "comm": c, "cores": round(k, 3)} for p, c, k in self.top]
        return out


def _read(root: str | os.PathLike[str], path: str) -> str:
    return (Path(root) / path.lstrip("/")).read_text(encoding="utf-8", errors="replace")


def _cpu_ticks(root: str | os.PathLike[str], cpus: Iterable[int]) -> int:
    """Busy clock ticks (all but idle and iowait) of the given CPUs, from `/proc/stat`."""
    wanted = {f"cpu{c}" for c in cpus}
    busy = 0
    for line in _read(root, "/proc/stat").splitlines():
        name, *fields = line.split()
        if name in wanted:
            ticks = [int(v) for v in fields]
            # user nice system idle iowait irq softirq steal guest guest_nice: idle and iowait
            # are free; guest time is already in user and nice; steal is a neighbour's.
            busy += sum(ticks[:8]) - ticks[3] - ticks[4]
    return busy


def _process_ticks(root: str | os.PathLike[str]) -> dict[int, tuple[str, int, int]]:
    """pid -> (command, utime + stime ticks, the CPU it last ran on) from every
    `/proc/[pid]/stat` (-1 where the CPU is not given)."""
    out = {}
    for entry in (Path(root) / "proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            text = (entry / "stat").read_text(encoding="utf-8", errors="replace")
        except OSError:
            continue  # the process ended while we looked
        comm = text[text.index("(") + 1 : text.rindex(")")]
        fields = text[text.rindex(")") + 2 :].split()
        cpu = int(fields[36]) if len(fields) > 36 else -1  # field 39, `processor`
        out[int(entry.name)] = (comm, int(fields[11]) + int(fields[12]), cpu)  # utime, stime
    return out


def host_load(
    *,
    root: str | os.PathLike[str] = "/",
    pid: int | None = None,
    cpus: Iterable[int] | None = None,
    window_s: float = WINDOW_S,
    sleep: Callable[[float], None] = time.sleep,
    clock: Callable[[], float] = time.monotonic,
    ticks_per_s: int | None = None,
) -> HostLoad:
    """Watch `/proc` for `window_s`: the load average, the busy ticks of `cpus` (default: this
    process's affinity) and the ticks of the processes that last ran on one of them, before
    and after. Call it just before and just after measuring."""
    own = os.getpid() if pid is None else pid
    watched = tuple(sorted(os.sched_getaffinity(0) if cpus is None else cpus))
    hz = ticks_per_s or os.sysconf("SC_CLK_TCK")
    t0, cpu0, procs0 = clock(), _cpu_ticks(root, watched), _process_ticks(root)
    sleep(window_s)
    t1, cpu1, procs1 = clock(), _cpu_ticks(root, watched), _process_ticks(root)
    loadavg = float(_read(root, "/proc/loadavg").split()[0])
    delta = {
        p: (c, t - procs0[p][1])
        for p, (c, t, cpu) in procs1.items()
        if p in procs0 and (cpu in watched or p == own)
    }
    seconds = hz * max(t1 - t0, window_s / 2)  # the window as it was (reading /proc takes time)
    busy = (cpu1 - cpu0) / seconds
    own_cores = delta.get(own, ("", 0))[1] / seconds
    others = sorted(
        ((p, c, t / seconds) for p, (c, t) in delta.items() if p != own and t > 0),
        key=lambda item: -item[2],
    )
    return HostLoad(
        loadavg_1m=loadavg,
        window_s=round(t1 - t0, 4),
        cpus=watched,
        busy_cores=busy,
        own_cores=own_cores,
        others_share=min(1.0, max(0.0, busy - own_cores) / len(watched)),
        top=tuple(others[:TOP_PROCESSES]),
    )


def thread_settings(pinned: str | None = None) -> dict[str, Any]:
    """Torch intra-/inter-op threads, OpenCV threads and the CPU affinity of this run."""
    import cv2
    import torch

    return {
        "torch_intra_op": torch.get_num_threads(),
        "torch_inter_op": torch.get_num_interop_threads(),
        "opencv": cv2.getNumThreads(),
        "affinity": sorted(os.sched_getaffinity(0)),
        "pinned": pinned,
    }


class CpuSpecError(ValueError):
    """A `--cpus` list that is malformed or names CPUs this machine does not have."""


def parse_cpus(spec: str, available: Iterable[int]) -> frozenset[int]:
    """`0-3,6` -> {0, 1, 2, 3, 6}; CpuSpecError when malformed or not all in `available`."""
    cpus: set[int] = set()
    for part in spec.split(","):
        lo, sep, hi = part.strip().partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise CpuSpecError(f"--cpus {spec!r}: expected CPU numbers and ranges like 0-3,6")
        first, last = int(lo), int(hi) if sep else int(lo)
        if last < first:
            raise CpuSpecError(f"--cpus {spec!r}: range {part.strip()} runs backwards")
        cpus.update(range(first, last + 1))
    missing = sorted(cpus - set(available))
    if missing:
        raise CpuSpecError(
            f"--cpus {spec!r}: no CPU {', '.join(map(str, missing))} on this machine "
            f"(available to this process: {_ranges(sorted(available))})"
        )
    return frozenset(cpus)


def _ranges(cpus: list[int]) -> str:
    parts, start = [], None
    for i, c in enumerate(cpus):
        start = c if start is None else start
        if i + 1 == len(cpus) or cpus[i + 1] != c + 1:
            parts.append(str(c) if start == c else f"{start}-{c}")
            start = None
    return ",".join(parts)


def pin_cpus(spec: str, *, root: str | os.PathLike[str] = "/") -> frozenset[int]:
    """Pin this process to `spec`'s CPUs (every thread it has now, and so every thread it
    starts later); CpuSpecError if a CPU does not exist or is not allowed to this process."""
    cpus = parse_cpus(spec, os.sched_getaffinity(0))
    _set_affinity(cpus, root)
    return cpus


@contextlib.contextmanager
def pinned(spec: str | None, *, root: str | os.PathLike[str] = "/") -> Iterator[frozenset[int]]:
    """`pin_cpus(spec)` for the duration of the block, then the previous affinity again
    (None: the affinity is left as it is)."""
    previous = frozenset(os.sched_getaffinity(0))
    if spec is None:
        yield previous
        return
    cpus = pin_cpus(spec, root=root)
    try:
        yield cpus
    finally:
        _set_affinity(previous, root)


def _set_affinity(cpus: frozenset[int], root: str | os.PathLike[str]) -> None:
    for tid in _threads(root):
        try:
            os.sched_setaffinity(tid, cpus)
        except ProcessLookupError:
            continue  # the thread ended


def _threads(root: str | os.PathLike[str]) -> list[int]:
    try:
        return [int(t.name) for t in (Path(root) / "proc/self/task").iterdir()]
    except OSError:
        return [0]  # no /proc: the calling thread only


class OthersMeter:
    """Other processes' CPU time on the watched CPUs, attributed to the stages that ran.

    The harness reports each sample's wall time (`add`); between rounds `tick` reads the busy
    ticks of the watched CPUs from `/proc/stat` (at most every METER_EVERY_NS) and this
    process's CPU time, and shares what the others used in the interval (busy less own) among
    the stages that ran in it, by their wall time. `share(stage)` is then the wall-time-weighted
    mean share of the watched CPUs that other processes used while that stage's samples ran.
    The kernel counts busy time in ticks, so one interval's reading is coarse; nothing is
    clamped until `share`, so the intervals' errors cancel.
    """

    def __init__(
        self,
        cpus: Iterable[int] | None = None,
        *,
        root: str | os.PathLike[str] = "/",
        clock: Callable[[], int] = time.monotonic_ns,
        own_cpu: Callable[[], int] = time.process_time_ns,
        ticks_per_s: int | None = None,
        every_ns: int = METER_EVERY_NS,
    ) -> None:
        self.cpus = tuple(sorted(os.sched_getaffinity(0) if cpus is None else cpus))
        self._root, self._clock, self._own = root, clock, own_cpu
        self._ns_per_tick = 1e9 / (ticks_per_s or os.sysconf("SC_CLK_TCK"))
        self._every = every_ns
        self._last = self._read()
        self._pending: dict[str, int] = {}
        self._others: dict[str, float] = {}
        self._wall: dict[str, int] = {}

    def _read(self) -> tuple[int, int, int]:
        return self._clock(), _cpu_ticks(self._root, self.cpus), self._own()

    def add(self, stage: str, wall_ns: int) -> None:
        self._pending[stage] = self._pending.get(stage, 0) + wall_ns

    def tick(self, *, force: bool = False) -> None:
        """Attribute the interval since the last reading, if it is long enough (or `force`)."""
        if not self._pending or (not force and self._clock() - self._last[0] < self._every):
            return
        t, busy, own = self._read()
        t0, busy0, own0 = self._last
        interval = max(t - t0, 1)
        others = (busy - busy0) * self._ns_per_tick - (own - own0)
        for stage, wall in self._pending.items():
            self._others[stage] = self._others.get(stage, 0.0) + others * wall / interval
            self._wall[stage] = self._wall.get(stage, 0) + wall
        self._pending.clear()
        self._last = (t, busy, own)

    def carry(self, stage: str, others_ns: float, wall_ns: int) -> None:
        """Start from totals measured before (a resumed run's)."""
        if wall_ns:
            self._others[stage] = others_ns
            self._wall[stage] = wall_ns

    def totals(self, stage: str) -> tuple[float, int]:
        """(others' CPU ns, wall ns) attributed to `stage` so far."""
        return self._others.get(stage, 0.0), self._wall.get(stage, 0)

    def share(self, stage: str) -> float | None:
        """Others' share of the watched CPUs while `stage` ran, 0..1 (None: it never ran)."""
        wall = self._wall.get(stage)
        if not wall:
            return None
        return min(1.0, max(0.0, self._others[stage] / wall / len(self.cpus)))


@dataclass(frozen=True)
class Evidence:
    """What `interfered` judges for one attempt at measuring a stage."""

    wall_ns: npt.NDArray[np.int64]
    #: Process CPU time per sample, or None when not recorded.
    cpu_ns: npt.NDArray[np.int64] | None
    #: A host (CPU-bound) stage; the CPU-time rules apply only to these.
    host: bool
    #: Other processes' share of the watched CPUs while its samples ran (`OthersMeter`), or
    #: None when not measured.
    others_share: float | None
    cpus: tuple[int, ...]

    def summary(self) -> dict[str, Any]:
        """The evidence as profile metadata (per-sample CPU times go to the samples file)."""
        return {
            "host": self.host,
            "n": int(self.wall_ns.size),
            "others_share": self.others_share,
            "cpu_per_wall": _cpu_per_wall(self),
            "starved_share": _starved_share(self),
            "p50_ms": _quantile_ms(self.wall_ns, 0.5),
            "p99_ms": _quantile_ms(self.wall_ns, 0.99),
            "interfered": interfered(self),
        }


def _quantile_ms(wall_ns: npt.NDArray[np.int64], q: float) -> float | None:
    return float(np.quantile(wall_ns, q)) / 1e6 if wall_ns.size else None


def _cpu_per_wall(e: Evidence) -> float | None:
    if e.cpu_ns is None or e.wall_ns.size == 0 or int(e.wall_ns.sum()) == 0:
        return None
    return float(e.cpu_ns.sum() / e.wall_ns.sum())


def _starved_share(e: Evidence) -> float | None:
    if e.cpu_ns is None or e.wall_ns.size == 0:
        return None
    return float(np.mean(e.cpu_ns < STARVED_CPU_PER_WALL * e.wall_ns))


def interfered(e: Evidence) -> str | None:
    """Why the stage's samples look interfered with (one line), or None (pure)."""
    if e.others_share is not None and e.others_share > OTHERS_SHARE_MAX:
        return (
            f"other processes used {e.others_share:.0%} of CPUs {_ranges(list(e.cpus))} while "
            f"its samples ran (limit {OTHERS_SHARE_MAX:.0%})"
        )
    if not e.host:
        return None
    starved = _starved_share(e)
    if starved is not None and starved > STARVED_SAMPLES_MAX:
        return (
            f"{starved:.1%} of samples got under {STARVED_CPU_PER_WALL:.0%} of their wall time "
            f"in CPU time (limit {STARVED_SAMPLES_MAX:.0%} of samples): waiting for a core"
        )
    ratio = _cpu_per_wall(e)
    if ratio is not None and ratio < CPU_PER_WALL_MIN:
        return f"process CPU time is {ratio:.0%} of wall time (minimum {CPU_PER_WALL_MIN:.0%})"
    return None


def _quietness(e: Evidence) -> tuple[float, float]:
    """Lower is quieter: others' share first, then the starved share."""
    return (e.others_share or 0.0, _starved_share(e) or 0.0)


def keep_quieter(attempts: Sequence[Evidence]) -> tuple[int, dict[str, Any]]:
    """Which attempt at a stage to keep (the quieter; the earlier on a tie) and the record the
    profile keeps: the kept attempt's evidence, every attempt's, why the first was judged
    interfered (null when it was measured once) and the slowdown of the noisiest other attempt
    against the kept one (its P50 and P99 over the kept one's; null with one attempt)."""
    if not attempts:
        raise ValueError("no attempt to choose from")
    kept = min(range(len(attempts)), key=lambda i: (_quietness(attempts[i]), i))
    record: dict[str, Any] = {
        **attempts[kept].summary(),
        "attempts": [e.summary() for e in attempts],
        "kept": kept,
        "remeasured": interfered(attempts[0]) if len(attempts) > 1 else None,
        "slowdown_p50": None,
        "slowdown_p99": None,
    }
    others = [e for i, e in enumerate(attempts) if i != kept]
    if others:
        noisiest = max(others, key=_quietness)
        for q, key in ((0.5, "slowdown_p50"), (0.99, "slowdown_p99")):
            base = _quantile_ms(attempts[kept].wall_ns, q)
            other = _quantile_ms(noisiest.wall_ns, q)
            record[key] = other / base if base and other is not None else None
    return kept, record
