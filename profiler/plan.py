"""From (service, configuration) pairs to the distinct stages that must be measured.

Every configuration's chain is its pipeline (`pipelines.pipeline`); steps are keyed by what
they compute, so a plan measures each once and shares it, and can say how much that saves.
A stage's untimed input for a frame source is the output of the shortest chain prefix that
leads to it there (for inference: the preprocessed frame, whatever codec a chain uses).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from models.catalog import Catalog, Configuration, Service, configuration_record
from pipelines import Options, Pipeline, StageSpec, Step, pipeline
from profiler.stages import Source

ROLES = ("vehicle", "cloud", "all")
_OP_ORDER = {
    **dict.fromkeys(("preprocess", "rasterize"), 0),
    **dict.fromkeys(("encode", "serialize"), 1),
    **dict.fromkeys(("decode", "deserialize"), 2),
    "mtr_inputs": 3,
    "infer": 4,
}

Inputs = tuple[tuple[str, tuple[Step, ...]], ...]
"""Per frame source a stage (or payload) runs on: the steps that make its input from a frame."""


@dataclass(frozen=True)
class Chain:
    """One (service, configuration): its pipeline on one frame source."""

    service: Service
    config: Configuration
    source: str
    pipeline: Pipeline

    @property
    def stages(self) -> tuple[tuple[str, str], ...]:
        """(stage id, side) of each step, in order."""
        return tuple((s.spec.id, s.side) for s in self.pipeline.steps)

    @property
    def payload(self) -> str | None:
        payload = self.pipeline.payload
        return payload.spec.id if payload is not None else None

    @property
    def result(self) -> str | None:
        result = self.pipeline.result
        return result.spec.id if result is not None else None

    def to_dict(self) -> dict[str, object]:
        return {
            **configuration_record(self.service, self.config),
            "payload": self.payload,
            "result": self.result,
            "stages": [{"stage_id": s, "side": side} for s, side in self.stages],
        }


@dataclass(frozen=True)
class Plan:
    chains: tuple[Chain, ...]
    specs: Mapping[str, StageSpec]  # every stage or payload any chain names
    steps: Mapping[str, Step]  # every stage any chain names
    inputs: Mapping[str, Inputs]  # per stage or payload: what makes its input, per source
    measured: tuple[str, ...]  # stage ids to time in this role, in run order
    payloads: tuple[str, ...]
    results: tuple[str, ...]  # what travels back, sized where the role measures the cloud
    role: str
    weights: Mapping[str, Any]  # model key -> checkpoint read for it

    def content_dependent(self, sid: str, kinds: Mapping[str, str]) -> bool:
        """Whether a stage's time depends on what its frame shows, so that its P99 is over
        frames and needs enough distinct ones (`kinds`: source name -> `frames` or `scenes`).
        Resizing a frame and a detector's fixed S x S input cost the same for any content;
        coding an image and every scene-size-dependent motion step do not."""
        op = self.specs[sid].op
        if op == "preprocess":
            return False
        if op == "infer":
            return any(kinds.get(source) == "scenes" for source, _ in self.inputs[sid])
        return True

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


def _shortest(prefixes: dict[str, tuple[Step, ...]], source: str, prefix: tuple[Step, ...]) -> None:
    known = prefixes.get(source)
    if known is None or len(prefix) < len(known):
        prefixes[source] = prefix


def build_plan(
    catalog: Catalog,
    pairs: Sequence[tuple[Service, Configuration]],
    frame_sets: Mapping[str, Source],
    role: str,
    *,
    implementation: str = "cv2",
    weights: Mapping[str, Any] | None = None,
) -> Plan:
    """The chains of `pairs` and the distinct stages the role must time; `weights` are the
    checkpoints read for model keys (the others get random weights)."""
    if role not in ROLES:
        raise ValueError(f"unknown role {role!r} (use {', '.join(ROLES)})")
    options = Options(implementation, dict(weights or {}))
    specs: dict[str, StageSpec] = {}
    steps: dict[str, Step] = {}
    inputs: dict[str, dict[str, tuple[Step, ...]]] = {}

    def add(spec: StageSpec) -> None:
        if specs.setdefault(spec.id, spec) != spec:
            raise ValueError(f"two different stages share the id {spec.id}")

    chains = []
    for service, config in pairs:
        source = frame_sets[service.name].name
        pipe = pipeline(catalog, service, config, source, options)
        chains.append(Chain(service, config, source, pipe))
        for k, step in enumerate(pipe.steps):
            add(step.spec)
            steps.setdefault(step.spec.id, step)
            _shortest(inputs.setdefault(step.spec.id, {}), source, pipe.steps[:k])
        for sent in (pipe.payload, pipe.result):
            if sent is not None:
                add(sent.spec)
                _shortest(inputs.setdefault(sent.spec.id, {}), source, pipe.steps[: sent.after])

    sides = _sides(role)
    timed = {s for ch in chains for s, side in ch.stages if side in sides}
    measured = tuple(sorted(timed, key=lambda s: (_OP_ORDER.get(specs[s].op, 9), s)))
    payloads = tuple(sorted({ch.payload for ch in chains if ch.payload is not None}))
    results = tuple(
        sorted({ch.result for ch in chains if ch.result is not None and "cloud" in sides})
    )
    used = {ch.config.model for ch in chains}
    return Plan(
        chains=tuple(chains),
        specs=specs,
        steps=steps,
        inputs={sid: tuple(per.items()) for sid, per in inputs.items()},
        measured=measured,
        payloads=payloads,
        results=results,
        role=role,
        weights={k: v for k, v in options.weights.items() if k in used},
    )
