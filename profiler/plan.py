"""From (service, configuration) pairs to the distinct stages that must be measured.

Every configuration is a chain of stages placed on a side; stages are keyed by what they
compute, so a plan measures each once and shares it, and can say how much that saves.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from models.catalog import Catalog, Codec, Configuration, ModelRef, Service
from models.checkpoints import CheckpointInfo
from models.registry import get_model_config
from profiler.frames import FrameSet
from profiler.preprocess import ResizePad
from profiler.stages import StageSpec, codec_spec, infer_spec, preprocess_spec

ROLES = ("vehicle", "cloud", "all")
_OP_ORDER = {"preprocess": 0, "encode": 1, "decode": 2, "infer": 3}


@dataclass(frozen=True)
class StageJob:
    """A spec plus what it takes to build the runnable stage."""

    spec: StageSpec
    source: str | None = None
    resize: ResizePad | None = None
    codec: Codec | None = None
    model: ModelRef | None = None
    weights: CheckpointInfo | None = None  # infer: the checkpoint read for it; None: random


@dataclass(frozen=True)
class Chain:
    """One (service, configuration): its stages in order with their sides, and its payload."""

    service: Service
    config: Configuration
    source: str
    stages: tuple[tuple[str, str], ...]
    payload: str | None

    def to_dict(self) -> dict[str, object]:
        return {
            **configuration_record(self.service, self.config),
            "payload": self.payload,
            "stages": [{"stage_id": s, "side": side} for s, side in self.stages],
        }


def configuration_record(service: Service, config: Configuration) -> dict[str, object]:
    """What a profile and `--list-configs` say about one (service, configuration)."""
    return {
        "service": service.name,
        "config": config.id,
        "task": config.task,
        "model": config.model,
        "side": config.side,
        "placement": config.placement,
        "codec": config.codec,
        "slo_ms": service.slo_ms,
    }


@dataclass(frozen=True)
class Plan:
    chains: tuple[Chain, ...]
    jobs: Mapping[str, StageJob]  # every stage or payload any chain names
    measured: tuple[str, ...]  # stage ids to time in this role, in run order
    payloads: tuple[str, ...]
    role: str

    def executions(self, samples: int, warmup: int) -> tuple[int, int]:
        """(executed, naive) as planned: every measured stage running samples + warm-up."""
        return self.executions_of(dict.fromkeys(self.measured, samples + warmup))

    def executions_of(self, runs: Mapping[str, int]) -> tuple[int, int]:
        """(executed, naive) for the runs (timed + warm-up) of each measured stage in `runs`:
        their sum, and what one loop per configuration would have run for the same samples
        (each configuration running every stage of its measured side(s) that many times)."""
        sides = _sides(self.role)
        naive = sum(runs.get(s, 0) for ch in self.chains for s, side in ch.stages if side in sides)
        return sum(runs.get(s, 0) for s in self.measured), naive


def _sides(role: str) -> tuple[str, ...]:
    return ("vehicle", "cloud") if role == "all" else (role,)


def model_config(model: ModelRef) -> Any:
    """The registered config of a catalog model, with the catalog's overrides."""
    return get_model_config(model.architecture, **model.overrides)


def resize_for(model: ModelRef, implementation: str) -> ResizePad:
    cfg = model_config(model)
    return ResizePad(cfg.input_size, cfg.fill_color, cfg.interpolation, implementation)


def build_plan(
    catalog: Catalog,
    pairs: Sequence[tuple[Service, Configuration]],
    frame_sets: Mapping[str, FrameSet],
    role: str,
    *,
    implementation: str = "cv2",
    weights: Mapping[str, CheckpointInfo] | None = None,
) -> Plan:
    """The chains of `pairs` and the distinct stages the role must time; `weights` are the
    checkpoints read for model keys (the others get random weights)."""
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r} (use {', '.join(ROLES)})")
    weights = weights or {}
    jobs: dict[str, StageJob] = {}

    def add(job: StageJob) -> str:
        known = jobs.setdefault(job.spec.id, job)
        if known != job:
            raise ValueError(f"two different stages share the id {job.spec.id}")
        return job.spec.id

    chains = []
    for service, config in pairs:
        source = frame_sets[service.name].name
        model = catalog.models[config.model]
        resize = resize_for(model, implementation)
        size = resize.size
        pre = add(StageJob(preprocess_spec(source, resize), source=source, resize=resize))
        info = weights.get(model.key)
        # The class count the model is built with: the catalog's, else the weights' own.
        classes = info.num_classes if info is not None else model_config(model).num_classes
        infer = add(
            StageJob(
                infer_spec(
                    model.key,
                    model.architecture,
                    size,
                    classes,
                    info.sha256 if info is not None else "random",
                ),
                model=model,
                resize=resize,
                weights=info,
            )
        )
        if config.side == "vehicle":
            stages = ((pre, "vehicle"), (infer, "vehicle"))
            chains.append(Chain(service, config, source, stages, None))
            continue
        codec = catalog.codecs[str(config.codec)]
        target = resize if config.placement == "input" else None

        def coded(
            op: str, src: str = source, c: Codec = codec, t: ResizePad | None = target
        ) -> str:
            return add(StageJob(codec_spec(op, src, c, t), source=src, resize=t, codec=c))

        payload = coded("payload")
        head = ((pre, "vehicle"),) if target is not None else ()
        transfer = () if codec.format == "raw" else ((coded("encode"), "vehicle"),)
        receive = () if codec.format == "raw" else ((coded("decode"), "cloud"),)
        tail = ((pre, "cloud"),) if target is None else ()
        stages = (*head, *transfer, *receive, *tail, (infer, "cloud"))
        chains.append(Chain(service, config, source, stages, payload))

    sides = _sides(role)
    timed = {s for ch in chains for s, side in ch.stages if side in sides}
    measured = tuple(sorted(timed, key=lambda s: (_OP_ORDER[jobs[s].spec.op], s)))
    payloads = tuple(sorted({ch.payload for ch in chains if ch.payload is not None}))
    return Plan(tuple(chains), jobs, measured, payloads, role)
