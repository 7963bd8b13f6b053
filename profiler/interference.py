"""Evidence that other work shared the CPU while a stage was measured, and CPU pinning.

Contention inflates a stage's tail without moving its median much, so a profile keeps the
evidence beside the samples: the process's CPU time per sample (a host stage that got less CPU
than wall time was waiting for a core), the load average and other processes' CPU share just
before and after the stage, and the thread settings and CPU affinity of the run. `interfered`
turns that evidence into a reason, or None, by the thresholds below.

The harness owns the clock; `CpuClock` is the only thing it adds around a timed run.
All `/proc` reads go through a root directory so tests can fake a machine.
"""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Generic, TypeVar

import numpy as np
import numpy.typing as npt

#: Other processes may use at most this share of the CPUs this process may run on.
OTHERS_SHARE_MAX = 0.10
#: The 1-minute load average may be at most this many runnable threads per online CPU.
LOAD_PER_CPU_MAX = 1.0
#: A host-stage sample whose process CPU time is below this share of its wall time waited for
#: a core (single- and multi-threaded stages alike use at least one core while they run).
STARVED_CPU_PER_WALL = 0.5
#: More starved samples than this share can move the P99 (1% of the samples lie above it).
STARVED_SAMPLES_MAX = 0.01
#: The stage's total process CPU time may fall at most this far below its total wall time.
CPU_PER_WALL_MIN = 0.8
#: How long `host_load` watches `/proc` (short: it runs before and after every stage).
WINDOW_S = 0.2
#: Busiest other processes kept as evidence.
TOP_PROCESSES = 3


class CpuClock:
    """Process CPU time per timed run, recorded beside the harness's wall time.

    Hook (profiler/harness.measure): `cpu = CpuClock(samples)` before the timed loop; in it,
    `cpu.start()` just before `t0 = clock()` and `cpu.stop(i)` just after `t1 = clock()`; then
    `cpu.times_ns[:n]` is the per-sample CPU time (all of the process's threads), to keep in
    the Measurement. The reads bracket the wall clock's, so the wall samples are unchanged.
    """

    def __init__(self, samples: int, clock: Callable[[], int] = time.process_time_ns) -> None:
        self.times_ns = np.zeros(samples, dtype=np.int64)
        self._clock = clock
        self._t0 = 0

    def start(self) -> None:
        self._t0 = self._clock()

    def stop(self, i: int) -> None:
        self.times_ns[i] = self._clock() - self._t0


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
    #: The busiest other processes: (pid, command, cores).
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


def _process_ticks(root: str | os.PathLike[str]) -> dict[int, tuple[str, int]]:
    """pid -> (command, utime + stime ticks) from every `/proc/[pid]/stat`."""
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
        out[int(entry.name)] = (comm, int(fields[11]) + int(fields[12]))  # utime, stime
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
    process's affinity) and every process's ticks, before and after. Call it just before and
    just after a stage is measured."""
    own = os.getpid() if pid is None else pid
    watched = tuple(sorted(os.sched_getaffinity(0) if cpus is None else cpus))
    hz = ticks_per_s or os.sysconf("SC_CLK_TCK")
    t0, cpu0, procs0 = clock(), _cpu_ticks(root, watched), _process_ticks(root)
    sleep(window_s)
    t1, cpu1, procs1 = clock(), _cpu_ticks(root, watched), _process_ticks(root)
    loadavg = float(_read(root, "/proc/loadavg").split()[0])
    delta = {p: (c, t - procs0[p][1]) for p, (c, t) in procs1.items() if p in procs0}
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


@dataclass(frozen=True)
class Evidence:
    """What `interfered` judges for one measured stage."""

    wall_ns: npt.NDArray[np.int64]
    #: Process CPU time per sample (CpuClock), or None when not recorded.
    cpu_ns: npt.NDArray[np.int64] | None
    #: A host (CPU-bound) stage; the CPU-time rules apply only to these.
    host: bool
    before: HostLoad
    after: HostLoad
    cpus_online: int

    def summary(self) -> dict[str, Any]:
        """The evidence as profile metadata (per-sample CPU times go to the samples file)."""
        return {
            "host": self.host,
            "cpu_per_wall": _cpu_per_wall(self),
            "starved_share": _starved_share(self),
            "before": self.before.to_dict(),
            "after": self.after.to_dict(),
            "cpus_online": self.cpus_online,
            "interfered": interfered(self),
        }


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
    for when, load in (("before", e.before), ("after", e.after)):
        if load.others_share > OTHERS_SHARE_MAX:
            top = ", ".join(f"{c} (pid {p}) {k:.2f} cores" for p, c, k in load.top)
            return (
                f"other processes used {load.others_share:.0%} of CPUs {_ranges(list(load.cpus))} "
                f"{when} the stage (limit {OTHERS_SHARE_MAX:.0%})" + (f": {top}" if top else "")
            )
    load_max = max(e.before.loadavg_1m, e.after.loadavg_1m)
    if load_max > LOAD_PER_CPU_MAX * e.cpus_online:
        return f"load average {load_max:.2f} above the {e.cpus_online} online CPUs"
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


T = TypeVar("T")


@dataclass(frozen=True)
class Watched(Generic[T]):
    """A measurement with its evidence, after at most one re-measurement."""

    result: T
    evidence: Evidence
    #: Why the first measurement was judged interfered (it was then measured again), or None.
    remeasured: str | None

    @property
    def interfered(self) -> str | None:
        """Why the kept measurement is interfered, or None: what the profile flags."""
        return interfered(self.evidence)

    def summary(self) -> dict[str, Any]:
        return {**self.evidence.summary(), "remeasured": self.remeasured}


def watched(
    measure_once: Callable[[], T],
    samples: Callable[[T], tuple[npt.NDArray[np.int64], npt.NDArray[np.int64] | None]],
    *,
    host: bool,
    load: Callable[[], HostLoad] = host_load,
    cpus_online: int | None = None,
    again: Callable[[T], bool] = lambda _: True,
) -> Watched[T]:
    """Measure between two `load()` readings; when the evidence says interfered and `again`
    allows it for that result (a run out of budget cannot redo a stage), measure once more
    and keep the second (still flagged if it is interfered too). `samples` gives a result's
    wall and CPU times per sample."""
    online = cpus_online or os.cpu_count() or 1
    first_reason = None
    for attempt in range(2):
        before = load()
        result = measure_once()
        after = load()
        evidence = Evidence(*samples(result), host, before, after, online)
        reason = interfered(evidence)
        if reason is None or attempt == 1 or not again(result):
            break
        first_reason = reason
    return Watched(result, evidence, first_reason)
