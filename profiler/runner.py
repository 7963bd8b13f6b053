"""Running a plan: build every stage, measure them in interleaved rounds, assemble the profile.

Each stage is built and warmed up in turn (a model stage's peak memory is read around that),
then all of them are measured together in rounds (profiler.harness.run_rounds): every round
runs each stage that still needs samples once, in a shuffled order, on the next frame of its
cycle. Other processes' CPU on the watched CPUs is measured while the rounds run and
attributed to the stages by their wall time (profiler.interference.OthersMeter); a stage the
evidence says was interfered with is measured once more, interleaved with the others that
were, and the quieter attempt kept. With `--precision` a stage stops at the first check
(n = 918, 1,836, ...) where its P99 claim holds and is precise enough. Then model stages get
an energy block where the platform has a counter, and payload sizes come from what the timed
runs produced (the rest computed untimed).

The samples so far are checkpointed every CHECKPOINT_EVERY_S and at a stop, so `--resume`
continues an interrupted run where it was; a budget stops cleanly with what was measured.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import math
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from formats.atomic import atomic_output
from formats.columns import check_types, read_table
from formats.errors import FormatError
from formats.metadata import read_metadata, with_metadata
from formats.profile import SAMPLE_SCHEMA, STAGE_SCHEMA
from formats.progress import Progress, grow
from formats.progress import progress as show_progress
from models.catalog import Catalog
from models.efficientdet.detector import INPUT_DTYPE, INPUT_MEMORY_FORMAT
from pipelines import Op, Step, size_bits
from profiler.device import DeviceInfo, device_state, environment
from profiler.frames import frames_digest
from profiler.harness import (
    CPU_TIMER,
    TIMER,
    Clock,
    Measurement,
    Track,
    run_for,
    run_rounds,
    warm_up,
)
from profiler.interference import (
    CPU_PER_WALL_MIN,
    OTHERS_SHARE_MAX,
    STARVED_CPU_PER_WALL,
    STARVED_SAMPLES_MAX,
    Evidence,
    OthersMeter,
    host_load,
    interfered,
    keep_quieter,
    thread_settings,
)
from profiler.plan import Plan
from profiler.resources import (
    ENERGY_MIN_RUNS,
    ENERGY_WINDOW_S,
    PeakMemory,
    energy_meter,
    energy_per_run,
)
from profiler.settings import RunSettings
from profiler.stages import Source, StepStage, Workspace
from profiler.stats import (
    ADAPTIVE_MAX_SAMPLES,
    DEPENDENCE_ALPHA,
    EXCEEDANCE_SHARES,
    NOISY_IQR_RATIO,
    P99_CONFIDENCE,
    P99_MIN_SAMPLES,
    PERCENTILE_METHOD,
    precise_enough,
    summarize,
)

CHECKPOINT_EVERY_S = 30.0
"""How often the rounds write the checkpoint (atomically; and whenever they stop)."""


class ResumeError(ValueError):
    """A checkpoint that belongs to a different run."""


@dataclass(frozen=True)
class ProfileRun:
    """What a run produced, before or after it is written."""

    stages: pa.Table
    samples: pa.Table
    meta: dict[str, Any]


def _source_frames(plan: Plan, frame_sets: Mapping[str, Source]) -> dict[str, Source]:
    return {fs.name: fs for fs in frame_sets.values() if fs.name in {c.source for c in plan.chains}}


FrameLabels = list[tuple[str, int]]
"""Per frame number a stage cycles over: (frame source, index of the frame in that source)."""


def _inputs(sid: str, plan: Plan, ws: Workspace) -> list[tuple[str, int, tuple[Step, ...]]]:
    """(source, frame, prefix) of each frame number a stage cycles over (a step on several
    sources, as inference, runs on their frames laid end to end)."""
    return [
        (source, i, prefix)
        for source, prefix in plan.inputs[sid]
        for i in range(ws.sources[source].n_frames)
    ]


def _build(
    sid: str, plan: Plan, ws: Workspace, device: DeviceInfo
) -> tuple[StepStage, FrameLabels, Op]:
    """The runnable stage of a step, the frames it cycles over (its frame numbers index them)
    and its op."""
    op = plan.steps[sid].make(device.torch_device)
    inputs = _inputs(sid, plan, ws)
    return StepStage(ws, op.run, inputs), [(s, i) for s, i, _ in inputs], op


def _fingerprint(plan: Plan, settings: RunSettings, device: DeviceInfo, frames_sha: str) -> str:
    """What must match for a checkpoint's samples to belong to this run. The measured stages'
    parameters include each inference stage's weights (their SHA-256) and class count."""
    blob = json.dumps(
        {
            "measured": [plan.specs[s].params_json + s for s in plan.measured],
            "samples": settings.samples,
            "task_samples": settings.task_samples,
            "warmup": settings.warmup,
            "precision": settings.precision,
            "max_samples": settings.max_samples,
            "seed": settings.seed,
            "device": device.to_dict(),
            "frames": frames_sha,
            "checkpoints": {key: info.sha256 for key, info in plan.weights.items()},
            "threads": torch.get_num_threads(),
            "opencv_threads": cv2.getNumThreads(),
        },
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()


@dataclass(frozen=True)
class _Done:
    """A stage's samples; `sources[i]` and `m.frames[i]` name sample i's frame (its source,
    and its index there)."""

    m: Measurement
    sources: npt.NDArray[np.object_]


def _labelled(m: Measurement, labels: FrameLabels) -> _Done:
    """The harness numbers frames by their position in `labels`: name them instead."""
    sources = np.array([labels[f][0] for f in m.frames], dtype=object)
    frames = np.array([labels[f][1] for f in m.frames], dtype=np.int64)
    return _Done(replace(m, frames=frames), sources)


def _measurements_table(done: list[_Done]) -> pa.Table:
    cols: dict[str, list[Any]] = {name: [] for name in SAMPLE_SCHEMA.names}
    for d in done:
        m = d.m
        cols["stage_id"] += [m.stage_id] * m.n
        cols["index"] += list(range(m.n))
        cols["source"] += d.sources.tolist()
        cols["frame"] += m.frames.tolist()
        cols["time_ns"] += m.times_ns.tolist()
        cols["cpu_ns"] += [None] * m.n if m.cpu_ns is None else m.cpu_ns.tolist()
        cols["round"] += [None] * m.n if m.rounds is None else m.rounds.tolist()
        cols["bits"] += [None] * m.n
    return pa.table(cols, schema=SAMPLE_SCHEMA)


@dataclass
class _StageState:
    """One stage's samples so far and, once judged, the record of its attempts."""

    times: list[int] = field(default_factory=list)
    cpu: list[int] = field(default_factory=list)
    rounds: list[int] = field(default_factory=list)
    #: Judged (and measured again if it had to be): `record` is keep_quieter's.
    final: bool = False
    record: dict[str, Any] | None = None
    #: Stopped at a check by the adaptive rule (it needs no more samples).
    stopped_early: bool = False
    #: Others' CPU and wall time the meter attributed to it so far (carried over a resume).
    others_ns: float = 0.0
    wall_ns: int = 0


@dataclass
class _RunState:
    """What the measuring has so far: a checkpoint holds exactly this."""

    stages: dict[str, _StageState] = field(default_factory=dict)
    weights: dict[str, dict[str, Any]] = field(default_factory=dict)  # loaded checkpoints
    next_round: int = 0
    stopped: str | None = None


def _read_checkpoint(path: Path, fingerprint: str, plan: Plan, settings: RunSettings) -> _RunState:
    """The samples of a checkpoint of this run; ResumeError unless it is readable, was made by
    a run with these settings, and holds for each stage it names (a measured stage of the plan)
    at most its planned samples, with non-negative times and their frames."""
    start_over = "delete it to start over"
    try:
        meta = read_metadata(path, required=False)
        table = read_table(path)
        check_types(path, table, SAMPLE_SCHEMA)
    except FormatError as exc:
        raise ResumeError(f"checkpoint {exc}; {start_over}") from None
    if meta.get("fingerprint") != fingerprint:
        raise ResumeError(
            f"checkpoint {path} was made by a run with other settings; "
            "rerun without --resume to start over"
        )
    missing = [
        c
        for c in ("stage_id", "source", "frame", "time_ns", "cpu_ns", "round")
        if c not in table.column_names
    ]
    weights, stages, next_round = meta.get("weights"), meta.get("stages"), meta.get("round")
    if (
        missing
        or not isinstance(weights, dict)
        or not isinstance(stages, dict)
        or not isinstance(next_round, int)
    ):
        raise ResumeError(f"checkpoint {path} is not a checkpoint of this toolkit; {start_over}")
    state = _RunState(weights=weights, next_round=next_round)
    planned = settings.stage_samples(plan)
    for sid, g in table.to_pandas().groupby("stage_id", sort=False):
        problem = _checkpoint_problem(str(sid), g, planned, stages.get(str(sid)))
        if problem is not None:
            raise ResumeError(f"checkpoint {path} {problem}; {start_over}")
        info = stages[str(sid)]
        state.stages[str(sid)] = _StageState(
            times=[int(v) for v in g["time_ns"]],
            cpu=[int(v) for v in g["cpu_ns"]],
            rounds=[int(v) for v in g["round"]],
            final=bool(info["final"]),
            record=info.get("record"),
            stopped_early=bool(info.get("stopped_early")),
            others_ns=float(info.get("others_ns", 0.0)),
            wall_ns=int(info.get("wall_ns", 0)),
        )
    return state


def _checkpoint_problem(sid: str, g: Any, planned: Mapping[str, int], info: Any) -> str | None:
    """What is wrong with one stage's samples in a checkpoint (a pandas group), if anything;
    `planned` holds the most timed samples of each stage this run measures."""
    if sid not in planned:
        return f"names stage {sid!r}, which this run does not measure"
    if len(g) > planned[sid]:
        return f"holds {len(g)} samples of {sid}, more than the {planned[sid]} planned"
    if not _progress_record(info):
        return f"has no record of {sid}'s progress"
    for column in ("time_ns", "cpu_ns", "round"):
        if g[column].isna().any() or (g[column] < 0).any():
            return f"has missing or negative times of {sid}"
    if g["frame"].isna().any() or (g["frame"] < 0).any() or g["source"].isna().any():
        return f"has samples of {sid} without their frame"
    return None


def _number(value: Any, *, integer: bool = False) -> bool:
    """A non-negative number (an int when `integer`; never a bool)."""
    if isinstance(value, bool) or not isinstance(value, int if integer else (int, float)):
        return False
    return bool(value >= 0)


def _progress_record(info: Any) -> bool:
    """A stage's progress as `_write_checkpoint` writes it: a judged stage has its interference
    record, with the fields its profile row reads of the types they have."""
    if not isinstance(info, dict) or not isinstance(info.get("final"), bool):
        return False
    others = info.get("others_ns")
    if not (
        isinstance(info.get("stopped_early"), bool)
        # Others' CPU so far may be a little below 0: /proc/stat counts in ticks and lags our
        # own CPU time; the meter clamps only the share it reports (profiler.interference).
        and isinstance(others, (int, float))
        and not isinstance(others, bool)
        and math.isfinite(others)
        and _number(info.get("wall_ns"), integer=True)
    ):
        return False
    record = info.get("record")
    if record is None:
        return not info["final"]
    return (
        isinstance(record, dict)
        and isinstance(record.get("interfered"), (str, type(None)))
        and all(
            record.get(k) is None or _number(record.get(k))
            for k in ("others_share", "slowdown_p99")
        )
    )


def _write_checkpoint(
    path: Path, state: _RunState, labels: Mapping[str, FrameLabels], fingerprint: str,
    s: RunSettings,
) -> None:  # fmt: skip
    meta = {
        "fingerprint": fingerprint,
        "warmup": s.warmup,
        "samples": s.samples,
        "weights": state.weights,
        "round": state.next_round,
        "stages": {
            sid: {
                "final": st.final,
                "record": st.record,
                "stopped_early": st.stopped_early,
                "others_ns": st.others_ns,
                "wall_ns": st.wall_ns,
            }
            for sid, st in state.stages.items()
        },
    }
    done = [
        _labelled(_measurement(sid, st, s.warmup, 0, len(labels[sid])), labels[sid])
        for sid, st in state.stages.items()
        if st.times
    ]
    with atomic_output(path) as tmp:
        pq.write_table(with_metadata(_measurements_table(done), meta), tmp)


def _measurement(
    sid: str, st: _StageState, warmup: int, requested: int, frames: int
) -> Measurement:
    """A stage's samples: sample j ran on frame number j % frames (the harness's cycle)."""
    n = len(st.times)
    return Measurement(
        sid,
        np.asarray(st.times, dtype=np.int64),
        np.arange(n, dtype=np.int64) % frames,
        warmup,
        requested,
        np.asarray(st.cpu, dtype=np.int64),
        np.asarray(st.rounds, dtype=np.int64),
    )


def _stage_row(
    spec: Any,
    d: _Done,
    device: str,
    record: Mapping[str, Any] | None,
    *,
    distinct_frames: int,
    content_dependent: bool,
    resources: Mapping[str, Any] | None,
    confidence: float,
) -> dict[str, Any]:
    """The stage's statistics; interference and resources from their records."""
    m = d.m
    assert m.n > 0, m.stage_id  # a stage with no samples (cut in its warm-up) has no row
    s = summarize(m.times_ns, unit="ns", confidence=confidence).to("ms")
    energy = (resources or {}).get("energy") or {}
    memory = (resources or {}).get("peak_memory") or {}
    row: dict[str, Any] = {
        "stage_id": m.stage_id,
        "op": spec.op,
        "source": spec.source,
        "params": spec.params_json,
        "device": device,
        "requested": m.requested,
        "warmup": m.warmup,
        **s.columns(),
        "enough_for_p99": s.enough_for_p99,
        "noisy": s.noisy,
        "interfered": None if record is None else record["interfered"] is not None,
        "distinct_frames": distinct_frames,
        "content_dependent": content_dependent,
        "others_cpu_share": None if record is None else record.get("others_share"),
        "slowdown": None if record is None else record.get("slowdown_p99"),
        "peak_memory_bytes": None if memory.get("value") is None else int(memory["value"]),
        "energy_j": energy.get("joules_per_run"),
    }
    for key in ("p99_upper_ms", "lag1_autocorr"):
        row[key] = None if np.isnan(row[key]) else row[key]
    return row


def _payload_row(pid: str, plan: Plan, bits: list[int]) -> dict[str, Any]:
    """Bits that cross the network per frame, in frame order: statistics and the P99 bound
    over frames (their n_effective counts how the largest sizes cluster in that order)."""
    ((source, _),) = plan.inputs[pid]
    s = summarize(bits)
    spec = plan.specs[pid]
    return {
        "stage_id": pid,
        "op": spec.op,
        "source": source,
        "params": spec.params_json,
        "requested": len(bits),
        "n": len(bits),
        "n_effective": s.n_effective,
        "lag1_autocorr": None if np.isnan(s.lag1) else s.lag1,
        "distinct_frames": len(bits),
        "warmup": 0,
        "bits_mean": s.mean,
        "bits_p50": s.p50,
        "bits_p99": s.p99,
        "bits_max": s.max,
        "bits_p99_upper": None if np.isnan(s.p99_upper) else s.p99_upper,
        "enough_for_p99": s.enough_for_p99,
    }


def _preprocess_meta(
    plan: Plan, sources: Mapping[str, Source], implementation: str
) -> dict[str, Any]:
    """The implementation and, per stage that describes itself (preprocessing: the library
    filter it applies), what it says for its source's frames."""
    filters = {}
    for sid, step in plan.steps.items():
        if step.describe is not None and step.spec.source is not None:
            h, w = sources[step.spec.source].frames[0].shape[:2]
            filters[sid] = step.describe(h, w)
    return {"implementation": implementation, "filters": filters}


def _numerics() -> dict[str, Any]:
    """The settings that change what inference computes, and so its time on CUDA."""
    return {
        "input_dtype": str(INPUT_DTYPE).removeprefix("torch."),
        "input_memory_format": INPUT_MEMORY_FORMAT,
        "cudnn_allow_tf32": torch.backends.cudnn.allow_tf32,
        "cuda_matmul_allow_tf32": torch.backends.cuda.matmul.allow_tf32,
        "cudnn_benchmark": torch.backends.cudnn.benchmark,
        "cudnn_deterministic": torch.backends.cudnn.deterministic,
        "float32_matmul_precision": torch.get_float32_matmul_precision(),
    }


def _harness_meta(settings: RunSettings, device: DeviceInfo, rounds: int) -> dict[str, Any]:
    adaptive = None
    if settings.precision is not None:
        adaptive = {
            "precision": settings.precision,
            "max_samples": settings.max_samples or ADAPTIVE_MAX_SAMPLES,
            "checks": list(settings.checks),
            "check_confidence": settings.confidence,
        }
    return {
        "timer": TIMER,
        "cpu_timer": CPU_TIMER,
        "samples": settings.samples,
        "task_samples": dict(settings.task_samples),
        "warmup": settings.warmup,
        "gc_disabled": True,
        "rounds": {"interleaved": True, "seed": settings.seed, "count": rounds},
        "percentile_method": PERCENTILE_METHOD,
        "p99_upper_confidence": P99_CONFIDENCE,
        "noise_threshold": NOISY_IQR_RATIO,
        "min_samples_p99": P99_MIN_SAMPLES,
        "dependence": {
            "exceedance_shares": list(EXCEEDANCE_SHARES),
            "alpha": DEPENDENCE_ALPHA,
        },
        "adaptive": adaptive,
        "cuda_sync": "torch.cuda.synchronize before each clock read" if device.is_cuda else None,
        "numerics": _numerics(),
    }


def _frames_meta(plan: Plan, sources: Mapping[str, Source], digest: str) -> dict[str, Any]:
    return {
        "sha256": digest,
        "sources": [
            {
                "name": fs.name,
                "kind": fs.kind,
                "origin": fs.origin,
                "stand_in": fs.stand_in,
                "provenance": dict(fs.provenance),
                "services": sorted({c.service.name for c in plan.chains if c.source == name}),
                "n_frames": fs.n_frames,
                "width": fs.width,
                "height": fs.height,
                "sha256": fs.sha256,
            }
            for name, fs in sources.items()
        ],
    }


_THRESHOLDS = {
    "others_share_max": OTHERS_SHARE_MAX,
    "starved_cpu_per_wall": STARVED_CPU_PER_WALL,
    "starved_samples_max": STARVED_SAMPLES_MAX,
    "cpu_per_wall_min": CPU_PER_WALL_MIN,
}


class _Run:
    """One run of a plan: the built stages and what measuring them needs."""

    def __init__(
        self,
        plan: Plan,
        ws: Workspace,
        device: DeviceInfo,
        settings: RunSettings,
        state: _RunState,
        *,
        deadline: int | None,
        save: Callable[[_RunState, Mapping[str, FrameLabels]], None],
        progress: bool,
        log: Callable[[str], None],
        clocks: tuple[Clock, Clock] | None = None,
    ) -> None:
        self.plan, self.ws, self.device, self.settings, self.state = (
            plan,
            ws,
            device,
            settings,
            state,
        )
        self.deadline, self._save, self.progress, self.log = deadline, save, progress, log
        self.clock: Clock | None = clocks[0] if clocks else None
        self.cpu_clock: Clock | None = clocks[1] if clocks else None
        self.sync = device.sync()
        self.schedule = settings.schedule(plan)
        for sid in plan.measured:  # every stage has a record and frames, built yet or not
            state.stages.setdefault(sid, _StageState())
        self.labels: dict[str, FrameLabels] = {
            sid: [(s, i) for s, i, _ in _inputs(sid, plan, ws)] for sid in plan.measured
        }
        kinds = {name: src.kind for name, src in ws.sources.items()}
        self.content = {sid: plan.content_dependent(sid, kinds) for sid in plan.measured}
        self.stages: dict[str, StepStage] = {}
        self.resources: dict[str, dict[str, Any]] = {}
        #: Bits of every output a timed run produced, by (stage id, source, frame).
        self.sizes: dict[tuple[str, str, int], int] = {}
        self._producers = {
            prefix[-1].spec.id
            for pid in (*plan.payloads, *plan.results)
            for _, prefix in plan.inputs[pid]
            if prefix
        }
        self._last_save = time.monotonic()
        #: Per stage, each attempt's evidence and samples.
        self._attempts: dict[str, list[tuple[Evidence, Track]]] = {}
        #: Wall seconds of each phase of the run (metadata status.phases_s).
        self.phases: dict[str, float] = {}
        #: Samples of a second attempt at a stage: as many as its first took.
        self._again: dict[str, int] = {}

    @contextlib.contextmanager
    def phase(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.phases[name] = round(self.phases.get(name, 0.0) + time.perf_counter() - t0, 3)

    def save(self) -> None:
        self._save(self.state, self.labels)
        self._last_save = time.monotonic()

    def _past_deadline(self) -> bool:
        return self.deadline is not None and time.perf_counter_ns() > self.deadline

    def build(self) -> bool:
        """Build and warm up every stage (a model stage inside PeakMemory); False when the
        budget ran out first."""
        for sid in self.plan.measured:
            st = self.state.stages[sid]
            step = self.plan.steps[sid]
            memory = PeakMemory(self.device) if step.accelerated else contextlib.nullcontext()
            with memory:
                stage, _, op = _build(sid, self.plan, self.ws, self.device)
                self.stages[sid] = stage
                if op.weights is not None:
                    key, record = op.weights
                    self.state.weights[key] = dict(record)
                if not st.final and not warm_up(
                    stage,
                    len(self.labels[sid]),
                    self.settings.warmup,
                    sync=self.sync,
                    deadline_ns=self.deadline,
                    clock=self.clock,
                ):
                    self.state.stopped = "budget"
                    return False
            if isinstance(memory, PeakMemory):
                self.resources[sid] = {"peak_memory": memory.reading.to_dict()}
        return True

    def _observe(self, meter: OthersMeter) -> Callable[[str, int, Any, int], None]:
        def observe(sid: str, frame: int, out: Any, wall_ns: int) -> None:
            meter.add(sid, wall_ns)
            source, i = self.labels[sid][frame]
            if sid in self._producers and (sid, source, i) not in self.sizes:
                self.sizes[sid, source, i] = size_bits(out)
            self.ws.remember(source, i, (*self._prefix_of(sid, source), self.plan.steps[sid]), out)

        return observe

    def _prefix_of(self, sid: str, source: str) -> tuple[Step, ...]:
        return next(prefix for s, prefix in self.plan.inputs[sid] if s == source)

    def _stop(self, bar: Progress) -> Callable[[str, Track], bool]:
        """The adaptive rule at a check: the claim holds and is precise enough, or can never
        hold (a content-dependent stage over too few distinct frames)."""
        precision = self.settings.precision

        def stop(sid: str, track: Track) -> bool:
            if precision is None or not self.schedule[sid][1]:
                return False
            hopeless = self.content[sid] and len(self.labels[sid]) < P99_MIN_SAMPLES
            s = summarize(track.times, confidence=self.settings.confidence)
            if hopeless or precise_enough(s, precision):
                self.state.stages[sid].stopped_early = True
                grow(bar, -(track.target - track.n))
                return True
            return False

        return stop

    def rounds(self, sids: list[str], attempt: int) -> bool:
        """Measure `sids` interleaved (attempt 0 continues from the state, a re-measurement
        starts afresh); False when the budget stopped it."""
        meter = OthersMeter()  # on the CPUs the run may use (pinned with --cpus)
        tracks: dict[str, Track] = {}
        for sid in sids:
            st = self.state.stages[sid] if attempt == 0 else _StageState()
            target = self.schedule[sid][0] if attempt == 0 else self._again[sid]
            track = Track(self.stages[sid], len(self.labels[sid]), target, st.times, st.cpu)
            track.rounds = st.rounds
            track.finished = st.stopped_early
            tracks[sid] = track
            if attempt == 0:
                meter.carry(sid, st.others_ns, st.wall_ns)
        total = sum(max(t.target - t.n, 0) for t in tracks.values() if t.active)
        what = "measuring" if attempt == 0 else "measuring again"

        def after_round() -> None:
            meter.tick()
            self.state.next_round += 1  # round numbers go on across attempts
            if attempt == 0:
                self._record_meter(meter, sids)
                if time.monotonic() - self._last_save >= CHECKPOINT_EVERY_S:
                    self.save()

        with show_progress(total, desc=what, unit="run", enabled=self.progress) as bar:
            done = run_rounds(
                tracks,
                sync=self.sync,
                deadline_ns=self.deadline,
                progress=bar.update,
                rng=np.random.default_rng((self.settings.seed, attempt, self.state.next_round)),
                checks=self.settings.checks,
                stop=self._stop(bar) if attempt == 0 else None,
                observe=self._observe(meter),
                after_round=after_round,
                first_round=self.state.next_round,
                clock=self.clock,
                cpu_clock=self.cpu_clock,
            )
        meter.tick(force=True)
        # A round the budget cut short is used up: a resume starts the next one.
        last = max((t.rounds[-1] for t in tracks.values() if t.rounds), default=-1)
        self.state.next_round = max(self.state.next_round, last + 1)
        for sid, track in tracks.items():
            evidence = Evidence(
                np.asarray(track.times, dtype=np.int64),
                np.asarray(track.cpu, dtype=np.int64),
                self._host(sid),
                meter.share(sid),
                meter.cpus,
            )
            self._attempts.setdefault(sid, []).append((evidence, track))
        if attempt == 0:
            self._record_meter(meter, sids)
        return done

    def _record_meter(self, meter: OthersMeter, sids: list[str]) -> None:
        for sid in sids:
            st = self.state.stages[sid]
            st.others_ns, st.wall_ns = meter.totals(sid)

    def _host(self, sid: str) -> bool:
        return not (self.device.is_cuda and self.plan.steps[sid].accelerated)

    def measure(self) -> None:
        """Rounds of every stage not yet judged, then one more attempt at those the evidence
        says were interfered with; the quieter attempt of each is kept."""
        todo = [sid for sid in self.plan.measured if not self.state.stages[sid].final]
        with self.phase("rounds"):
            finished = not todo or self.rounds(todo, 0)
        if not finished:  # the rows say what the samples so far show; a resume goes on
            self.state.stopped = "budget"
            for sid in todo:
                self.state.stages[sid].record = keep_quieter([self._attempts[sid][0][0]])[1]
            self.save()
            return
        self.save()
        first = {sid: self._attempts[sid][0] for sid in todo} if todo else {}
        again = [sid for sid, (e, _) in first.items() if interfered(e) is not None]
        for sid in again:
            self.log(f"{sid}: measuring again ({interfered(first[sid][0])})")
        if again:  # as many samples as the first attempt took
            self._again = {sid: first[sid][1].n for sid in again}
            with self.phase("measured_again"):
                finished = self.rounds(again, 1)
            if not finished:
                self.state.stopped = "budget"
                self._attempts = {sid: self._attempts[sid][:1] for sid in self._attempts}
        for sid in todo:
            attempts = self._attempts[sid]
            kept, record = keep_quieter([e for e, _ in attempts])
            st = self.state.stages[sid]
            track = attempts[kept][1]
            st.times, st.cpu, st.rounds = track.times, track.cpu, track.rounds
            st.final, st.record = True, record
            if record["interfered"] is not None:
                self.log(f"warning: {sid} is flagged interfered: {record['interfered']}")
        self.save()

    def energy(self) -> None:
        """An energy block per model stage where the platform counts energy."""
        models = [sid for sid in self.plan.measured if self.plan.steps[sid].accelerated]
        if not models:
            return
        with energy_meter(self.device) as (counter, why):
            for sid in models:
                res = self.resources.setdefault(sid, {})
                if counter is None or self._past_deadline():
                    reason = why if counter is None else "the budget ran out before it"
                    res["energy"] = {"joules_per_run": None, "source": None, "unavailable": reason}
                    continue
                block = functools.partial(
                    run_for,
                    self.stages[sid],
                    len(self.labels[sid]),
                    min_s=ENERGY_WINDOW_S,
                    min_runs=ENERGY_MIN_RUNS,
                    sync=self.sync,
                    deadline_ns=self.deadline,
                )
                res["energy"] = energy_per_run(counter, block)

    def payloads(self) -> tuple[list[dict[str, Any]], pa.Table]:
        """Payload and result rows with their per-frame sizes: from the timed runs' outputs
        where they produced them, computed (untimed) for the rest."""
        rows = []
        cols: dict[str, list[Any]] = {name: [] for name in SAMPLE_SCHEMA.names}
        for pid in (*self.plan.payloads, *self.plan.results):
            ((source, prefix),) = self.plan.inputs[pid]
            producer = prefix[-1].spec.id if prefix else None
            n = self.ws.sources[source].n_frames
            bits = [self._size(producer, source, i, prefix) for i in range(n)]
            rows.append(_payload_row(pid, self.plan, bits))
            cols["stage_id"] += [pid] * n
            cols["index"] += list(range(n))
            cols["source"] += [source] * n
            cols["frame"] += list(range(n))
            for empty in ("time_ns", "cpu_ns", "round"):
                cols[empty] += [None] * n
            cols["bits"] += bits
        return rows, pa.table(cols, schema=SAMPLE_SCHEMA)

    def _size(self, producer: str | None, source: str, i: int, prefix: tuple[Step, ...]) -> int:
        known = self.sizes.get((producer, source, i)) if producer is not None else None
        return known if known is not None else size_bits(self.ws.output(source, i, prefix))

    def done(self) -> list[tuple[str, _Done]]:
        """Every stage with samples, named by frame."""
        out = []
        for sid in self.plan.measured:
            st = self.state.stages.get(sid)
            if st is None or not st.times:
                continue
            k = len(self.labels[sid])
            m = _measurement(sid, st, self.settings.warmup, self.schedule[sid][0], k)
            out.append((sid, _labelled(m, self.labels[sid])))
        return out


def run_plan(
    plan: Plan,
    catalog: Catalog,
    frame_sets: Mapping[str, Source],
    device: DeviceInfo,
    settings: RunSettings,
    *,
    checkpoint: Path | None = None,
    resume: bool = False,
    progress: bool = True,
    log: Callable[[str], None] = lambda _: None,
    clocks: tuple[Clock, Clock] | None = None,
) -> ProfileRun:
    """Measure every stage of the plan (sharing them), compute payload sizes, assemble.
    `clocks` (wall, process CPU) replace the harness's for the samples: a simulated machine."""
    started = time.perf_counter_ns()
    deadline = None if settings.budget_s is None else started + int(settings.budget_s * 1e9)
    sources = _source_frames(plan, frame_sets)
    frames_sha = frames_digest(sources.values())
    fingerprint = _fingerprint(plan, settings, device, frames_sha)
    state = _RunState()
    if resume and checkpoint is not None:
        if checkpoint.is_file():
            state = _read_checkpoint(checkpoint, fingerprint, plan, settings)
            finished = sum(st.final for st in state.stages.values())
            log(
                f"resuming: {finished} of {len(plan.measured)} stages measured, "
                f"{sum(len(st.times) for st in state.stages.values())} samples kept"
            )
        else:
            log(f"no checkpoint at {checkpoint}: starting fresh")

    def save(s: _RunState, labels: Mapping[str, FrameLabels]) -> None:
        if checkpoint is not None:
            _write_checkpoint(checkpoint, s, labels, fingerprint, settings)

    ws = Workspace(sources)
    state_start = device_state(device)
    before = host_load()
    run = _Run(
        plan,
        ws,
        device,
        settings,
        state,
        deadline=deadline,
        save=save,
        progress=progress,
        log=log,
        clocks=clocks,
    )
    run.save()  # a run stopped before its first round can still be resumed
    with run.phase("build_and_warm_up"):
        built = run.build()
    if built:
        run.measure()
    else:
        run.save()
    if state.stopped is None:
        with run.phase("energy"):
            run.energy()
    after = host_load()
    state_end = device_state(device)
    measured = run.done()
    with run.phase("payloads"):
        payload_rows, payload_samples = run.payloads()
    # Only model steps run on the accelerator; image work runs on the host's CPU.
    rows = [
        _stage_row(
            plan.specs[sid],
            d,
            device.torch_device if plan.steps[sid].accelerated else "cpu",
            state.stages[sid].record,
            distinct_frames=len(set(zip(d.sources.tolist(), d.m.frames.tolist(), strict=True))),
            content_dependent=run.content[sid],
            resources=run.resources.get(sid),
            confidence=settings.confidence if run.schedule[sid][1] else P99_CONFIDENCE,
        )
        for sid, d in measured
    ]
    samples = pa.concat_tables([_measurements_table([d for _, d in measured]), payload_samples])
    executed, naive = plan.executions_of({sid: d.m.n + d.m.warmup for sid, d in measured})
    meta = {
        "role": plan.role,
        "device": {**device.to_dict(), "state": {"start": state_start, "end": state_end}},
        "environment": environment(),
        "harness": _harness_meta(settings, device, state.next_round),
        "preprocess": _preprocess_meta(plan, sources, settings.implementation),
        "catalog": {"path": catalog.path, "sha256": catalog.sha256},
        "frames": _frames_meta(plan, sources, frames_sha),
        "checkpoints": state.weights,
        "interference": {
            "threads": thread_settings(settings.cpus),
            "thresholds": _THRESHOLDS,
            "before": before.to_dict(),
            "after": after.to_dict(),
            "stages": {sid: state.stages[sid].record for sid, _ in measured},
        },
        "resources": {"stages": run.resources},
        "configurations": [c.to_dict() for c in plan.chains],
        "executions": {
            "executed": executed,
            "naive": naive,
            "ratio": naive / executed if executed else None,
        },
        "status": {
            "complete": state.stopped is None,
            "stopped": state.stopped,
            "elapsed_s": round((time.perf_counter_ns() - started) / 1e9, 3),
            "phases_s": run.phases,
        },
    }
    return ProfileRun(pa.Table.from_pylist(rows + payload_rows, schema=STAGE_SCHEMA), samples, meta)
