"""Running a plan: build each stage, hand it to the harness, and assemble the profile.

A checkpoint of finished stages is written after each one, so `--resume` continues an
interrupted run; a budget stops cleanly with what was measured. Each stage is measured between
two readings of the host's load (profiler.interference.watched): a stage the evidence says was
interfered with is measured once more, and flagged in its row if it still is.
"""

from __future__ import annotations

import functools
import hashlib
import json
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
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
from pipelines import Op, StageSpec, size_bits
from profiler.device import DeviceInfo, device_state, environment
from profiler.frames import frames_digest
from profiler.harness import TIMER, Measurement, Stage, measure
from profiler.interference import host_load, thread_settings, watched
from profiler.plan import Plan
from profiler.settings import RunSettings
from profiler.stages import Source, StepStage, Workspace
from profiler.stats import (
    NOISY_IQR_RATIO,
    P99_CONFIDENCE,
    P99_MIN_SAMPLES,
    PERCENTILE_METHOD,
    summarize,
)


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


def _build(
    sid: str, plan: Plan, ws: Workspace, device: DeviceInfo
) -> tuple[Stage, FrameLabels, Op]:
    """The runnable stage of a step, the frames it cycles over (its frame numbers index them;
    a step on several sources, as inference, runs on their frames laid end to end) and its op."""
    op = plan.steps[sid].make(device.torch_device)
    inputs = [
        (source, i, prefix)
        for source, prefix in plan.inputs[sid]
        for i in range(ws.sources[source].n_frames)
    ]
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
    return _Done(
        Measurement(m.stage_id, m.times_ns, frames, m.warmup, m.requested, m.cpu_ns), sources
    )


def _measurements_table(done: list[_Done]) -> pa.Table:
    cols: dict[str, list[Any]] = {
        "stage_id": [],
        "index": [],
        "source": [],
        "frame": [],
        "time_ns": [],
        "cpu_ns": [],
    }
    for d in done:
        m = d.m
        cols["stage_id"] += [m.stage_id] * m.n
        cols["index"] += list(range(m.n))
        cols["source"] += d.sources.tolist()
        cols["frame"] += m.frames.tolist()
        cols["time_ns"] += m.times_ns.tolist()
        cols["cpu_ns"] += [None] * m.n if m.cpu_ns is None else m.cpu_ns.tolist()
    cols["bits"] = [None] * len(cols["stage_id"])
    return pa.table(cols, schema=SAMPLE_SCHEMA)


def _read_checkpoint(path: Path, fingerprint: str, plan: Plan, settings: RunSettings) -> _RunState:
    """The finished stages of a checkpoint of this run; ResumeError unless it is readable, was
    made by a run with these settings, and holds for each stage it names (a measured stage of
    the plan) exactly the planned number of samples, with non-negative times."""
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
    missing = [c for c in ("stage_id", "source", "frame", "time_ns") if c not in table.column_names]
    weights = meta.get("weights", {})
    if missing or not isinstance(weights, dict):
        raise ResumeError(f"checkpoint {path} is not a checkpoint of this toolkit; {start_over}")
    done = {}
    planned = settings.stage_samples(plan)
    for sid, g in table.to_pandas().groupby("stage_id", sort=False):
        problem = _checkpoint_problem(str(sid), g, planned)
        if problem is not None:
            raise ResumeError(f"checkpoint {path} {problem}; {start_over}")
        done[str(sid)] = _Done(
            Measurement(
                str(sid),
                g["time_ns"].to_numpy(np.int64),
                g["frame"].to_numpy(np.int64),
                settings.warmup,
                planned[str(sid)],
                _cpu_times(g),
            ),
            g["source"].to_numpy(object),
        )
    evidence = meta.get("interference", {})
    if not isinstance(evidence, dict):
        raise ResumeError(f"checkpoint {path} is not a checkpoint of this toolkit; {start_over}")
    return _RunState(done=done, weights=weights, evidence=evidence)


def _cpu_times(group: Any) -> npt.NDArray[np.int64] | None:
    """A checkpointed stage's CPU times, or None (a checkpoint from before they were kept)."""
    if "cpu_ns" not in group or group["cpu_ns"].isna().any():
        return None
    return np.asarray(group["cpu_ns"].to_numpy(), dtype=np.int64)


def _checkpoint_problem(sid: str, g: Any, planned: Mapping[str, int]) -> str | None:
    """What is wrong with one stage's samples in a checkpoint (a pandas group), if anything;
    `planned` holds the timed samples of each stage this run measures."""
    if sid not in planned:
        return f"names stage {sid!r}, which this run does not measure"
    if len(g) != planned[sid]:
        return f"holds {len(g)} samples of {sid}, not {planned[sid]}"
    if g["time_ns"].isna().any() or (g["time_ns"] < 0).any():
        return f"has missing or negative times of {sid}"
    if g["frame"].isna().any() or (g["frame"] < 0).any() or g["source"].isna().any():
        return f"has samples of {sid} without their frame"
    return None


def _write_checkpoint(path: Path, state: _RunState, fingerprint: str, s: RunSettings) -> None:
    meta = {
        "fingerprint": fingerprint,
        "warmup": s.warmup,
        "samples": s.samples,
        "weights": state.weights,
        "interference": state.evidence,
    }
    table = _measurements_table(list(state.done.values()))
    with atomic_output(path) as tmp:
        pq.write_table(with_metadata(table, meta), tmp)


def _growing(
    measure_once: Callable[[], Measurement], bar: Progress, runs: int
) -> Callable[[], Measurement]:
    """`measure_once`, growing the bar's total by its `runs` each time it is called again (a
    stage measured again), so the count and ETA stay true."""
    calls = 0

    def once() -> Measurement:
        nonlocal calls
        if calls:
            grow(bar, runs)
        calls += 1
        return measure_once()

    return once


def _stage_row(
    spec: StageSpec, m: Measurement, device: str, evidence: Mapping[str, Any] | None
) -> dict[str, Any]:
    """The stage's statistics; `interfered` from its evidence (null when there is none)."""
    assert m.n > 0, m.stage_id  # a stage with no samples (cut in its warm-up) has no row
    s = summarize(m.times_ns, unit="ns", confidence=P99_CONFIDENCE).to("ms")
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
        "interfered": None if evidence is None else evidence["interfered"] is not None,
    }
    row["p99_upper_ms"] = None if np.isnan(row["p99_upper_ms"]) else row["p99_upper_ms"]
    return row


def _payload(pid: str, plan: Plan, ws: Workspace) -> tuple[dict[str, Any], list[int]]:
    """Bits that cross the network per frame: the vehicle steps' output (a payload), or all
    steps' (a result, travelling back)."""
    ((source, prefix),) = plan.inputs[pid]
    n = ws.sources[source].n_frames
    bits = [size_bits(ws.output(source, i, prefix)) for i in range(n)]
    s = summarize(bits)
    spec = plan.specs[pid]
    row: dict[str, Any] = {
        "stage_id": pid,
        "op": spec.op,
        "source": source,
        "params": spec.params_json,
        "requested": n,
        "n": n,
        "warmup": 0,
        "bits_mean": s.mean,
        "bits_p50": s.p50,
        "bits_p99": s.p99,
        "bits_max": s.max,
        "enough_for_p99": s.enough_for_p99,
    }
    return row, bits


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


@dataclass
class _RunState:
    """What the measuring loop has so far: a checkpoint holds exactly this."""

    done: dict[str, _Done] = field(default_factory=dict)
    weights: dict[str, dict[str, Any]] = field(default_factory=dict)  # loaded checkpoints
    #: Per measured stage, its interference evidence (`Watched.summary()`).
    evidence: dict[str, dict[str, Any]] = field(default_factory=dict)
    stopped: str | None = None
    partial: _Done | None = None  # the stage a budget cut short in its timed runs


def _measure_all(
    plan: Plan,
    ws: Workspace,
    device: DeviceInfo,
    settings: RunSettings,
    state: _RunState,
    *,
    deadline: int | None,
    save: Callable[[_RunState], None],
    progress: bool,
    log: Callable[[str], None],
) -> None:
    """Measure the stages not yet done, one at a time, saving progress after each."""
    sync = device.sync()
    todo = [s for s in plan.measured if s not in state.done]
    samples = settings.stage_samples(plan)
    save(state)  # a run stopped before its first stage can still be resumed
    with show_progress(sum(samples[s] for s in todo), unit="run", enabled=progress) as bar:
        for sid in todo:
            if deadline is not None and time.perf_counter_ns() > deadline:
                state.stopped = "budget"
                return
            bar.set_description(sid)
            stage, labels, op = _build(sid, plan, ws, device)
            if op.weights is not None:
                key, record = op.weights
                state.weights[key] = dict(record)
            timed = functools.partial(
                measure,
                sid,
                stage,
                range(len(labels)),
                samples=samples[sid],
                warmup=settings.warmup,
                sync=sync,
                deadline_ns=deadline,
                progress=bar.update,
            )
            once = _growing(timed, bar, samples[sid])
            w = watched(
                once,
                lambda m: (m.times_ns, m.cpu_ns),
                host=not (device.is_cuda and plan.steps[sid].accelerated),
                load=host_load,
                again=lambda m: m.complete,  # a budget-cut stage has no time left to redo
            )
            m = w.result
            state.evidence[sid] = w.summary()
            if w.remeasured is not None:
                log(f"{sid}: measured again ({w.remeasured})")
            if w.interfered is not None:
                log(f"warning: {sid} is flagged interfered: {w.interfered}")
            del stage, op, once, timed, w
            if device.is_cuda:
                torch.cuda.empty_cache()
            if not m.complete:
                state.stopped = "budget"
                # Cut in its timed runs: reported, not checkpointed (a resume measures it
                # again). Cut in its warm-up (no samples): neither.
                state.partial = _labelled(m, labels) if m.n else None
                return
            state.done[sid] = _labelled(m, labels)
            save(state)


def _payloads(plan: Plan, ws: Workspace) -> tuple[list[dict[str, Any]], pa.Table]:
    """Payload rows and their per-frame sizes; untimed, so computed for every role (results
    where the role measures the cloud side)."""
    rows = []
    cols: dict[str, list[Any]] = {name: [] for name in SAMPLE_SCHEMA.names}
    for pid in (*plan.payloads, *plan.results):
        row, bits = _payload(pid, plan, ws)
        rows.append(row)
        n = len(bits)
        cols["stage_id"] += [pid] * n
        cols["index"] += list(range(n))
        cols["source"] += [row["source"]] * n
        cols["frame"] += list(range(n))
        cols["time_ns"] += [None] * n
        cols["cpu_ns"] += [None] * n
        cols["bits"] += bits
    return rows, pa.table(cols, schema=SAMPLE_SCHEMA)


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


def _harness_meta(settings: RunSettings, device: DeviceInfo) -> dict[str, Any]:
    return {
        "timer": TIMER,
        "samples": settings.samples,
        "task_samples": dict(settings.task_samples),
        "warmup": settings.warmup,
        "gc_disabled": True,
        "percentile_method": PERCENTILE_METHOD,
        "p99_upper_confidence": P99_CONFIDENCE,
        "noise_threshold": NOISY_IQR_RATIO,
        "min_samples_p99": P99_MIN_SAMPLES,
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
) -> ProfileRun:
    """Measure every stage of the plan (sharing them), compute payload sizes, assemble."""
    started = time.perf_counter_ns()
    deadline = None if settings.budget_s is None else started + int(settings.budget_s * 1e9)
    sources = _source_frames(plan, frame_sets)
    frames_sha = frames_digest(sources.values())
    fingerprint = _fingerprint(plan, settings, device, frames_sha)
    state = _RunState()
    if resume and checkpoint is not None:
        if checkpoint.is_file():
            state = _read_checkpoint(checkpoint, fingerprint, plan, settings)
            log(f"resuming: {len(state.done)} of {len(plan.measured)} stages already measured")
        else:
            log(f"no checkpoint at {checkpoint}: starting fresh")

    def save(s: _RunState) -> None:
        if checkpoint is not None:
            _write_checkpoint(checkpoint, s, fingerprint, settings)

    ws = Workspace(sources)
    state_start = device_state(device)
    _measure_all(
        plan,
        ws,
        device,
        settings,
        state,
        deadline=deadline,
        save=save,
        progress=progress,
        log=log,
    )
    state_end = device_state(device)
    cut = {state.partial.m.stage_id: state.partial} if state.partial is not None else {}
    measured = [d for s in plan.measured if (d := state.done.get(s) or cut.get(s)) is not None]
    payload_rows, payload_samples = _payloads(plan, ws)
    # Only model steps run on the accelerator; image work runs on the host's CPU.
    rows = [
        _stage_row(
            plan.specs[d.m.stage_id],
            d.m,
            device.torch_device if plan.steps[d.m.stage_id].accelerated else "cpu",
            state.evidence.get(d.m.stage_id),
        )
        for d in measured
    ]
    samples = pa.concat_tables([_measurements_table(measured), payload_samples])
    executed, naive = plan.executions_of({d.m.stage_id: d.m.n + d.m.warmup for d in measured})
    env = environment()
    meta = {
        "role": plan.role,
        "device": {**device.to_dict(), "state": {"start": state_start, "end": state_end}},
        "environment": env,
        "harness": _harness_meta(settings, device),
        "preprocess": _preprocess_meta(plan, sources, settings.implementation),
        "catalog": {"path": catalog.path, "sha256": catalog.sha256},
        "frames": _frames_meta(plan, sources, frames_sha),
        "checkpoints": state.weights,
        "interference": {
            "threads": thread_settings(settings.cpus),
            "stages": {d.m.stage_id: state.evidence.get(d.m.stage_id) for d in measured},
        },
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
        },
    }
    return ProfileRun(pa.Table.from_pylist(rows + payload_rows, schema=STAGE_SCHEMA), samples, meta)
