"""The measuring harness: it alone holds the clock (as MLPerf LoadGen does).

A stage offers an untimed `prepare(frame)` and a timed `run(x)`; nothing inside a stage reads a
timer. Timing hygiene lives here: warm-up runs excluded, garbage collection off inside the timed
loop, device synchronisation before the clock is read, a deadline for budgets (checked during
the warm-up too). Beside each wall-clock sample it keeps the process's CPU time over the same
run, read outside the wall clock's reads so it does not lengthen them: a host stage that got
less CPU than wall time was waiting for a core.

Stages are measured in rounds (`run_rounds`): each round runs every stage that still needs
samples once, in a shuffled order, each on the next frame of its own frame cycle. A burst of
interference then slows one sample of many stages instead of many samples of one, so a stage's
samples are much closer to independent, which its P99 bound assumes (profiler.stats measures
what dependence remains). The clocks are parameters so tests can drive the harness with a
simulated machine.
"""

from __future__ import annotations

import contextlib
import gc
import time
from collections.abc import Callable, Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

TIMER = "time.perf_counter_ns"
CPU_TIMER = "time.process_time_ns"
_PROGRESS_EVERY = 16  # samples between progress callbacks: keeps the loop's overhead tiny

Clock = Callable[[], int]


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
    #: The round each sample was taken in (None: not recorded, or measured alone).
    rounds: npt.NDArray[np.int64] | None = None

    @property
    def n(self) -> int:
        return int(self.times_ns.size)

    @property
    def complete(self) -> bool:
        return self.n == self.requested


@dataclass
class Track:
    """One stage's place in a run of rounds: what it has measured so far. Sample j runs on
    frame number j % frames, so a resumed track continues the cycle where it stopped."""

    stage: Stage
    frames: int
    #: The most samples it takes (with checks, it may stop at one of them earlier).
    target: int
    times: list[int] = field(default_factory=list)
    cpu: list[int] = field(default_factory=list)
    rounds: list[int] = field(default_factory=list)
    #: Stopped by its rule at a check (or its target reached).
    finished: bool = False

    def __post_init__(self) -> None:
        if self.frames < 1:
            raise ValueError("a stage needs at least one frame to run on")
        if self.target < 1:
            raise ValueError("samples must be at least 1")

    @property
    def n(self) -> int:
        return len(self.times)

    @property
    def active(self) -> bool:
        return not self.finished and self.n < self.target

    def measurement(self, stage_id: str, warmup: int) -> Measurement:
        n = self.n
        return Measurement(
            stage_id,
            np.asarray(self.times, dtype=np.int64),
            np.arange(n, dtype=np.int64) % self.frames,
            warmup,
            self.target,
            np.asarray(self.cpu, dtype=np.int64),
            np.asarray(self.rounds, dtype=np.int64),
        )


def _no_sync() -> None:
    return None


@contextlib.contextmanager
def _gc_off(collect: bool) -> Iterator[None]:
    """No collector pauses inside the block (after one collection, when `collect`)."""
    if collect:
        gc.collect()
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


#: Called after each timed run, outside the clocks: (stage id, frame number, output, wall ns).
Observer = Callable[[str, int, Any, int], None]


def warm_up(
    stage: Stage,
    frames: int,
    runs: int,
    *,
    sync: Callable[[], None] | None = None,
    deadline_ns: int | None = None,
    clock: Clock | None = None,
) -> bool:
    """`runs` untimed runs over the first frames; False once the clock passes `deadline_ns`
    (checked before the first run and after each), True when they all ran."""
    sync = sync or _no_sync
    clock = clock or time.perf_counter_ns
    deadline = deadline_ns if deadline_ns is not None else np.iinfo(np.int64).max
    if clock() > deadline:
        return False
    with _gc_off(collect=False):
        for i in range(runs):
            stage.run(stage.prepare(i % frames))
            sync()
            if clock() > deadline:
                return False
    return True


def run_for(
    stage: Stage,
    frames: int,
    *,
    min_s: float,
    min_runs: int,
    sync: Callable[[], None] | None = None,
    deadline_ns: int | None = None,
    clock: Clock | None = None,
) -> tuple[int, int]:
    """Run the stage back to back over its frames until at least `min_runs` runs and `min_s`
    seconds have passed (or the deadline): (runs, elapsed ns). What a counter read around it
    (energy) divides by."""
    sync = sync or _no_sync
    clock = clock or time.perf_counter_ns
    deadline = deadline_ns if deadline_ns is not None else np.iinfo(np.int64).max
    inputs = [stage.prepare(i) for i in range(min(frames, max(min_runs, 1)))]
    runs = 0
    with _gc_off(collect=False):
        t0 = clock()
        now = t0
        while (runs < min_runs or now - t0 < min_s * 1e9) and now <= deadline:
            stage.run(inputs[runs % len(inputs)])
            sync()
            runs += 1
            now = clock()
    return runs, now - t0


def run_rounds(
    tracks: Mapping[str, Track],
    *,
    sync: Callable[[], None] | None = None,
    deadline_ns: int | None = None,
    progress: Callable[[int], object] | None = None,
    rng: np.random.Generator | None = None,
    checks: Collection[int] = (),
    stop: Callable[[str, Track], bool] | None = None,
    observe: Observer | None = None,
    after_round: Callable[[], None] | None = None,
    clock: Clock | None = None,
    cpu_clock: Clock | None = None,
    first_round: int = 0,
) -> bool:
    """Measure the active tracks in rounds until each reaches its target or, at a sample count
    in `checks`, `stop(stage_id, track)` says it may stop; True when all finished, False when
    the clock passed `deadline_ns` (the run in progress completes; what was measured is kept).

    Each round shuffles the active stages with `rng` (a lone stage runs back to back). `sync`
    (None: nothing to wait for) is called after every run, before the clock is read;
    `observe` sees every run's output and `after_round` runs between rounds, both untimed.
    """
    sync = sync or _no_sync
    clock = clock or time.perf_counter_ns
    cpu_clock = cpu_clock or time.process_time_ns
    rng = rng or np.random.default_rng()
    deadline = deadline_ns if deadline_ns is not None else np.iinfo(np.int64).max
    active = [sid for sid, t in tracks.items() if t.active]
    if active and clock() > deadline:  # preparing may have used up the budget
        return False
    since_progress = 0
    round_number = first_round
    with _gc_off(collect=True):
        while active:
            order = [active[i] for i in rng.permutation(len(active))] if len(active) > 1 else active
            for sid in order:
                t = tracks[sid]
                j = t.n
                frame = j % t.frames
                x = t.stage.prepare(frame)
                run = t.stage.run
                c0 = cpu_clock()
                t0 = clock()
                out = run(x)
                sync()
                t1 = clock()
                c1 = cpu_clock()
                t.times.append(t1 - t0)
                t.cpu.append(c1 - c0)
                t.rounds.append(round_number)
                if observe is not None:
                    observe(sid, frame, out, t1 - t0)
                del x, out
                if t1 > deadline:
                    if progress is not None:
                        progress(since_progress + 1)
                    return False
                since_progress += 1
                if progress is not None and since_progress >= _PROGRESS_EVERY:
                    progress(since_progress)
                    since_progress = 0
            round_number += 1
            if after_round is not None:
                after_round()
            for sid in order:
                t = tracks[sid]
                if t.n >= t.target or (t.n in checks and stop is not None and stop(sid, t)):
                    t.finished = True
            active = [sid for sid in active if tracks[sid].active]
    if progress is not None and since_progress:
        progress(since_progress)
    return True


class _Prepared:
    """A stage whose inputs are prepared once per frame, up front: frame number i is
    `frames[i]` of the stage."""

    def __init__(self, stage: Stage, frames: Sequence[int]) -> None:
        self._inputs = [stage.prepare(f) for f in frames]
        self.run = stage.run

    def prepare(self, frame: int) -> Any:
        return self._inputs[frame]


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
    clock: Clock | None = None,
) -> Measurement:
    """One stage alone: `samples` runs back to back, cycling over `frames`, after `warmup`
    untimed runs (the harness of a single-stage round; benchmarks and tests use it).

    Once the clock passes `deadline_ns` it stops after the run in progress: during the timed
    runs keeping what it measured, during the warm-up (or before it) with no samples at all.
    """
    if samples < 1:
        raise ValueError("samples must be at least 1")
    if not frames:
        raise ValueError(f"stage {stage_id}: no frames to run on")
    frame_ids = np.asarray(frames, dtype=np.int64)
    prepared = _Prepared(stage, frames)
    track = Track(prepared, len(frame_ids), samples)
    if warm_up(prepared, track.frames, warmup, sync=sync, deadline_ns=deadline_ns, clock=clock):
        run_rounds(
            {stage_id: track},
            sync=sync,
            deadline_ns=deadline_ns,
            progress=progress,
            clock=clock,
        )
    m = track.measurement(stage_id, warmup)
    return Measurement(stage_id, m.times_ns, frame_ids[m.frames], warmup, samples, m.cpu_ns, None)
