"""Running a plan: build each stage, hand it to the harness, and assemble the profile.

A checkpoint of finished stages is written after each one, so `--resume` continues an
interrupted run; a budget stops cleanly with what was measured.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import hashlib
import json
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from tqdm import tqdm

from models.catalog import Catalog
from models.registry import create_model
from profiler import storage
from profiler.device import DeviceInfo, environment
from profiler.frames import FrameSet, frames_digest
from profiler.harness import TIMER, Measurement, Stage, measure
from profiler.inference import InferStage
from profiler.plan import Plan, StageJob
from profiler.stages import DecodeStage, EncodeStage, PreprocessStage, Workspace
from profiler.stats import NOISY_IQR_RATIO, P99_MIN_SAMPLES, PERCENTILE_METHOD, summarize

P99_UPPER_CONFIDENCE = 0.95


class ResumeError(ValueError):
    """A checkpoint that belongs to a different run."""


@dataclass(frozen=True)
class RunSettings:
    samples: int
    warmup: int
    budget_s: float | None = None
    checkpoints: Mapping[str, str] = field(default_factory=dict)  # model key -> weights file
    implementation: str = "cv2"


@dataclass(frozen=True)
class ProfileRun:
    """What a run produced, before or after it is written."""

    stages: pa.Table
    samples: pa.Table
    meta: dict[str, Any]


def checkpoint_path(out: str | Path) -> Path:
    """`x.parquet`'s resume checkpoint is `x.checkpoint.parquet`, beside it."""
    p = Path(out)
    return p.with_name(f"{p.name.removesuffix('.parquet')}.checkpoint.parquet")


def _source_frames(plan: Plan, frame_sets: Mapping[str, FrameSet]) -> dict[str, FrameSet]:
    return {fs.name: fs for fs in frame_sets.values() if fs.name in {c.source for c in plan.chains}}


def _build(
    job: StageJob, ws: Workspace, device: DeviceInfo, settings: RunSettings
) -> tuple[Stage, list[int]]:
    """The runnable stage and the frame numbers it cycles over."""
    op = job.spec.op
    if op == "infer":
        assert job.model is not None and job.resize is not None
        detector = create_model(
            job.model.architecture,
            checkpoint=settings.checkpoints.get(job.model.key),
            input_size=job.model.input_size,
            normalization=job.model.normalization,
        )
        inputs = [(s, job.resize, i) for s, fs in ws.sources.items() for i in range(fs.n_frames)]
        stage = InferStage(ws, detector, torch.device(device.torch_device), inputs)
        return stage, list(range(len(inputs)))
    assert job.source is not None
    frames = list(range(ws.sources[job.source].n_frames))
    if op == "preprocess":
        assert job.resize is not None
        return PreprocessStage(ws, job.source, job.resize), frames
    assert job.codec is not None
    cls = EncodeStage if op == "encode" else DecodeStage
    return cls(ws, job.source, job.codec, job.resize), frames


def _fingerprint(plan: Plan, settings: RunSettings, device: DeviceInfo, frames_sha: str) -> str:
    blob = json.dumps(
        {
            "measured": [plan.jobs[s].spec.params_json + s for s in plan.measured],
            "samples": settings.samples,
            "warmup": settings.warmup,
            "device": device.to_dict(),
            "frames": frames_sha,
            "checkpoints": dict(settings.checkpoints),
            "threads": torch.get_num_threads(),
        },
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()


def _measurements_table(measurements: list[Measurement]) -> pa.Table:
    cols: dict[str, list[Any]] = {"stage_id": [], "index": [], "frame": [], "time_ns": []}
    for m in measurements:
        cols["stage_id"] += [m.stage_id] * m.n
        cols["index"] += list(range(m.n))
        cols["frame"] += m.frames.tolist()
        cols["time_ns"] += m.times_ns.tolist()
    cols["bits"] = [None] * len(cols["stage_id"])
    return pa.table(cols, schema=storage.SAMPLE_SCHEMA)


def _read_checkpoint(path: Path, fingerprint: str) -> _RunState:
    meta = json.loads((pq.read_schema(path).metadata or {}).get(b"turbo", b"{}"))
    if meta.get("fingerprint") != fingerprint:
        raise ResumeError(
            f"checkpoint {path} was made by a run with other settings; "
            "rerun without --resume to start over"
        )
    table = pq.read_table(path).to_pandas()
    done = {
        str(sid): Measurement(
            str(sid),
            g["time_ns"].to_numpy(np.int64),
            g["frame"].to_numpy(np.int64),
            int(meta["warmup"]),
            int(meta["samples"]),
        )
        for sid, g in table.groupby("stage_id", sort=False)
    }
    return _RunState(done=done, weights=meta.get("weights", {}))


def _write_checkpoint(path: Path, state: _RunState, fingerprint: str, s: RunSettings) -> None:
    meta = {
        "fingerprint": fingerprint,
        "warmup": s.warmup,
        "samples": s.samples,
        "weights": state.weights,
    }
    table = _measurements_table(list(state.done.values()))
    with storage.atomic_output(path) as tmp:
        pq.write_table(table.replace_schema_metadata({"turbo": json.dumps(meta)}), tmp)


@contextlib.contextmanager
def _progress(total: int, enabled: bool) -> Iterator[tqdm]:
    bar = tqdm(total=total, unit="run", disable=not enabled, dynamic_ncols=True, leave=False)
    try:
        yield bar
    finally:
        bar.close()


def _stage_row(job: StageJob, m: Measurement, device: str) -> dict[str, Any]:
    s = summarize(m.times_ns, unit="ns", confidence=P99_UPPER_CONFIDENCE).to("ms")
    row: dict[str, Any] = {
        "stage_id": m.stage_id,
        "op": job.spec.op,
        "source": job.spec.source,
        "params": job.spec.params_json,
        "device": device,
        "requested": m.requested,
        "warmup": m.warmup,
        **s.columns(),
        "enough_for_p99": s.enough_for_p99,
        "noisy": s.noisy,
    }
    row["p99_upper_ms"] = None if np.isnan(row["p99_upper_ms"]) else row["p99_upper_ms"]
    return row


def _payload(job: StageJob, ws: Workspace) -> tuple[dict[str, Any], list[int]]:
    assert job.source is not None and job.codec is not None
    n = ws.sources[job.source].n_frames
    bits = [ws.payload_bits(job.source, job.codec, job.resize, i) for i in range(n)]
    s = summarize(bits)
    row = {
        "stage_id": job.spec.id,
        "op": "payload",
        "source": job.source,
        "params": job.spec.params_json,
        "requested": n,
        "n": n,
        "warmup": 0,
        "bits_mean": s.mean,
        "bits_p50": s.p50,
        "bits_p99": s.p99,
        "bits_max": s.max,
    }
    return row, bits


def _preprocess_meta(
    plan: Plan, sources: Mapping[str, FrameSet], implementation: str
) -> dict[str, Any]:
    """The implementation and, per preprocess stage, the library filter it applies."""
    filters = {}
    for sid, job in plan.jobs.items():
        if job.spec.op == "preprocess" and job.resize is not None and job.source is not None:
            h, w = sources[job.source].frames[0].shape[:2]
            filters[sid] = job.resize.library_interpolation(h, w)
    return {"implementation": implementation, "filters": filters}


@dataclass
class _RunState:
    """What the measuring loop has so far: a checkpoint holds exactly this."""

    done: dict[str, Measurement] = field(default_factory=dict)
    weights: dict[str, dict[str, Any]] = field(default_factory=dict)  # loaded checkpoints
    stopped: str | None = None
    partial: Measurement | None = None  # the stage a budget cut short


def _weights_meta(stage: Stage) -> dict[str, Any] | None:
    if not isinstance(stage, InferStage) or stage.detector.checkpoint is None:
        return None
    info = stage.detector.checkpoint
    return {
        "path": info.path,
        "sha256": info.sha256,
        "format": info.format,
        "num_classes": info.num_classes,
        "normalization": stage.detector.config.normalization,
    }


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
) -> None:
    """Measure the stages not yet done, one at a time, saving progress after each."""
    sync = device.sync() or (lambda: None)
    todo = [s for s in plan.measured if s not in state.done]
    save(state)  # a run stopped before its first stage can still be resumed
    with _progress(len(todo) * settings.samples, progress) as bar:
        for sid in todo:
            if deadline is not None and time.perf_counter_ns() > deadline:
                state.stopped = "budget"
                return
            bar.set_description(sid)
            job = plan.jobs[sid]
            stage, frames = _build(job, ws, device, settings)
            weights = _weights_meta(stage)
            if weights is not None and job.model is not None:
                state.weights[job.model.key] = weights
            m = measure(
                sid,
                stage,
                frames,
                samples=settings.samples,
                warmup=settings.warmup,
                sync=sync,
                deadline_ns=deadline,
                progress=bar.update,
            )
            del stage
            if device.is_cuda:
                torch.cuda.empty_cache()
            if not m.complete:
                state.stopped = "budget"
                state.partial = m  # reported, not checkpointed: a resume measures it again
                return
            state.done[sid] = m
            save(state)


def _payloads(plan: Plan, ws: Workspace) -> tuple[list[dict[str, Any]], pa.Table]:
    """Payload rows and their per-frame sizes; untimed, so computed for every role."""
    rows = []
    cols: dict[str, list[Any]] = {name: [] for name in storage.SAMPLE_SCHEMA.names}
    for pid in plan.payloads:
        row, bits = _payload(plan.jobs[pid], ws)
        rows.append(row)
        n = len(bits)
        cols["stage_id"] += [pid] * n
        cols["index"] += list(range(n))
        cols["frame"] += list(range(n))
        cols["time_ns"] += [None] * n
        cols["bits"] += bits
    return rows, pa.table(cols, schema=storage.SAMPLE_SCHEMA)


def _harness_meta(settings: RunSettings, device: DeviceInfo) -> dict[str, Any]:
    return {
        "timer": TIMER,
        "samples": settings.samples,
        "warmup": settings.warmup,
        "gc_disabled": True,
        "percentile_method": PERCENTILE_METHOD,
        "p99_upper_confidence": P99_UPPER_CONFIDENCE,
        "noise_threshold": NOISY_IQR_RATIO,
        "min_samples_p99": P99_MIN_SAMPLES,
        "cuda_sync": "torch.cuda.synchronize before each clock read" if device.is_cuda else None,
    }


def _frames_meta(plan: Plan, sources: Mapping[str, FrameSet], digest: str) -> dict[str, Any]:
    return {
        "sha256": digest,
        "sources": [
            {
                "name": fs.name,
                "origin": fs.origin,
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
    frame_sets: Mapping[str, FrameSet],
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
    if resume and checkpoint is not None and checkpoint.is_file():
        state = _read_checkpoint(checkpoint, fingerprint)
        state.done = {k: v for k, v in state.done.items() if k in plan.measured}
        log(f"resuming: {len(state.done)} of {len(plan.measured)} stages already measured")

    def save(s: _RunState) -> None:
        if checkpoint is not None:
            _write_checkpoint(checkpoint, s, fingerprint, settings)

    ws = Workspace(sources)
    _measure_all(plan, ws, device, settings, state, deadline=deadline, save=save, progress=progress)
    cut = {state.partial.stage_id: state.partial} if state.partial is not None else {}
    measured = [m for s in plan.measured if (m := state.done.get(s) or cut.get(s)) is not None]
    payload_rows, payload_samples = _payloads(plan, ws)
    ws.release()
    # Only inference runs on the accelerator; image work runs on the host's CPU.
    rows = [
        _stage_row(
            plan.jobs[m.stage_id],
            m,
            device.torch_device if plan.jobs[m.stage_id].spec.op == "infer" else "cpu",
        )
        for m in measured
    ]
    samples = pa.concat_tables([_measurements_table(measured), payload_samples])
    executed, naive = plan.executions(settings.samples, settings.warmup)
    env = environment()
    meta = {
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "toolkit": {"name": "turbo-toolkit", "version": env["packages"]["turbo-toolkit"]},
        "role": plan.role,
        "device": device.to_dict(),
        "environment": env,
        "harness": _harness_meta(settings, device),
        "preprocess": _preprocess_meta(plan, sources, settings.implementation),
        "catalog": {"path": catalog.path, "sha256": catalog.sha256},
        "frames": _frames_meta(plan, sources, frames_sha),
        "checkpoints": state.weights,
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
    return ProfileRun(
        pa.Table.from_pylist(rows + payload_rows, schema=storage.STAGE_SCHEMA), samples, meta
    )
