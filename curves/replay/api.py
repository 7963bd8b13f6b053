"""`turbo-curves replay` as a function: read and check the traces, run every (trace, policy)
replay, join their logs, summarise them, and write the result (formats.replay).

Everything that can be refused is checked here, before any replay runs: the traces, the RTT
source, each trace against the period, the policies (an allocator is loaded once here), the
baselines' configurations and the size of the log.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from curves.bundle import Bundle
from curves.errors import CurvesInputError
from curves.replay.harness import (
    MAX_FRAMES,
    ReplaySettings,
    catalog,
    frame_count,
    replay_duration,
    rtt_source,
    services_of,
)
from curves.replay.jobs import Job, run_jobs
from curves.replay.link import cut, repeated
from curves.replay.metrics import summary
from curves.replay.policies import BUILT_IN, load_allocator
from curves.simulate import single_cloud_config
from formats.replay import write_replay
from formats.traces import Trace, read_trace


@dataclass(frozen=True)
class ReplayResult:
    """The joined per-frame and per-period logs, the summary (what `--json` prints) and the
    metadata the output file records."""

    frames: pa.Table
    periods: pa.Table
    summary: dict[str, Any]
    meta: dict[str, Any]

    def write(self, path: str | Path) -> None:
        """The output Parquet file (docs/replay-format.md), atomically."""
        write_replay(path, self.frames, self.periods, self.meta)


def read_traces(paths: Sequence[str | Path], trace_format: str | None = None) -> list[Trace]:
    """The capacity traces, each read once (formats.traces); a path given twice is refused."""
    names = [str(p) for p in paths]
    if not names:
        raise CurvesInputError("replay needs at least one --trace")
    if len(set(names)) != len(names):
        raise CurvesInputError("a --trace is given twice")
    return [read_trace(p, trace_format) for p in paths]


def _check(
    bundle: Bundle, traces: Sequence[Trace], rtt: Trace | None, settings: ReplaySettings
) -> None:
    info = catalog(bundle, settings.fps)
    for name in settings.policies:
        if name in ("b1", "b2"):
            wanted = settings.baselines.b1_config if name == "b1" else settings.baselines.b2_config
            for spec in services_of(bundle):
                try:
                    single_cloud_config(spec, wanted)
                except ValueError as exc:
                    raise CurvesInputError(f"{name}: {exc}") from None
        elif ":" in name:
            load_allocator(name)
        elif name not in BUILT_IN:
            raise CurvesInputError(
                f"unknown policy {name!r}: use {', '.join(BUILT_IN)} or MODULE:FUNCTION"
            )
    total = 0
    n = len(info.services)
    for trace in traces:
        duration = replay_duration(trace, settings)
        rtt_source(trace, rtt, settings)
        for i, (service, hz) in enumerate(zip(info.services, info.fps.tolist(), strict=True)):
            if duration * hz <= i / n:
                raise CurvesInputError(
                    f"{trace.path}: {service} at {hz:g} Hz captures no frame in {duration:g} s"
                )
        total += frame_count(duration, info.fps.tolist()) * len(settings.policies)
    if total > MAX_FRAMES:
        raise CurvesInputError(
            f"the replay would log {total:,} frames, more than {MAX_FRAMES:,}: replay less "
            "(--duration, fewer traces or policies)"
        )


def _described(trace: Trace, settings: ReplaySettings) -> dict[str, Any]:
    """A trace as the summary and the metadata name it."""
    assert trace.uplink_bps is not None
    duration = replay_duration(trace, settings)
    edges, capacity = repeated(trace.edges_s, trace.uplink_bps * settings.scale, duration)
    mean = float(cut(edges, capacity, np.array([0.0, duration])).mean[0])
    return {"name": trace.path, "duration_s": duration, "mean_mbps": mean / 1e6}


def run(
    bundle: Bundle,
    traces: Sequence[Trace],
    settings: ReplaySettings,
    *,
    rtt: Trace | None = None,
    workers: int = 1,
    backend: str = "local",
    progress: bool = True,
) -> ReplayResult:
    """Replay every policy of `settings` over every trace (RTT: `settings.rtt_ms`, else the
    `rtt` trace, else each trace's own column)."""
    _check(bundle, traces, rtt, settings)
    jobs = [Job(t, t.path, p) for t in traces for p in settings.policies]
    logs = run_jobs(bundle, jobs, rtt, settings, workers, backend, progress)
    frames = pa.concat_tables([log.frames for log in logs]).unify_dictionaries()
    periods = pa.concat_tables([log.periods for log in logs]).unify_dictionaries()
    described = [_described(t, settings) for t in traces]
    info = catalog(bundle, settings.fps)
    fps = dict(zip(info.services, info.fps.tolist(), strict=True))
    result = summary(frames, periods, described, settings.policies, fps)
    meta = {
        "bundle": {"id": bundle.bundle_id, "path": bundle.path},
        "traces": [
            {**d, "path": t.path, "format": t.format, "sha256": t.sha256, "scale": settings.scale}
            for d, t in zip(described, traces, strict=True)
        ],
        "rtt": _rtt_meta(rtt, settings),
        "settings": {**settings.to_dict(), "fps": fps},
        "summary": result,
    }
    return ReplayResult(frames, periods, result, meta)


def _rtt_meta(rtt: Trace | None, settings: ReplaySettings) -> dict[str, Any]:
    if settings.rtt_ms is not None:
        return {"source": "constant", "rtt_ms": settings.rtt_ms}
    if rtt is not None:
        return {"source": "rtt-trace", "path": rtt.path, "format": rtt.format, "sha256": rtt.sha256}
    return {"source": "trace"}
