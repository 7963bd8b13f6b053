"""Pipelines: what a (service, configuration) does, as its ordered steps.

A step is a frozen stage spec (operation, canonical parameters, frame source; keyed by what
determines its cost, never by the configuration, so configurations share steps), the side it
runs on, and how to make its callable. Task families register a builder that turns a
(catalog, service, configuration, options) into a `Pipeline`; `pipeline` is the one function
that says what a configuration does. The profiler times the steps; `fold` runs all of them over
one frame for an evaluator, through the same callables.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from models.catalog import Catalog, Configuration, Service

SIDES = ("vehicle", "cloud")


@dataclass(frozen=True)
class StageSpec:
    """What is measured: an operation with canonical parameters on one frame source."""

    id: str
    op: str
    source: str | None
    params: tuple[tuple[str, Any], ...] = field(default=())

    @property
    def params_json(self) -> str:
        return json.dumps(dict(self.params), sort_keys=True)


@dataclass(frozen=True)
class Op:
    """A step made runnable: `run` is the pure function of the previous step's output that
    the harness times; `weights`, for a model step, is (model key, what a profile records about
    the loaded weights)."""

    run: Callable[[Any], Any]
    weights: tuple[str, Mapping[str, Any]] | None = None


@dataclass(frozen=True)
class Step:
    """One stage of a pipeline on its side. `make(device)` builds the callable (a model step
    builds its model on the torch device; image steps ignore it). Steps are equal when their
    specs and sides are: `make` and `describe` follow from the spec."""

    spec: StageSpec
    side: str
    make: Callable[[str], Op] = field(compare=False)
    #: Runs on the accelerator (model steps); others run on the host's CPU.
    accelerated: bool = False
    #: What the profile notes about the step for a frame of (height, width), e.g. the filter.
    describe: Callable[[int, int], str] | None = field(default=None, compare=False)


@dataclass(frozen=True)
class Payload:
    """What crosses the network: the output of the first `after` steps (the vehicle's)."""

    spec: StageSpec
    after: int


@dataclass(frozen=True)
class Pipeline:
    """The ordered steps of one (service, configuration), its payload (None on the vehicle),
    `restore`, which maps the last step's output of a frame back to that frame's coordinates
    (detections in original-image pixels, say), and `result`, where a family records what
    travels back (the output of all `after` steps; None: not recorded)."""

    steps: tuple[Step, ...]
    payload: Payload | None
    restore: Callable[[Any, tuple[int, ...]], Any] = field(compare=False)
    result: Payload | None = None

    def __post_init__(self) -> None:
        sides = [s.side for s in self.steps]
        if any(side not in SIDES for side in sides) or sides != sorted(sides, reverse=True):
            raise ValueError(f"steps must run on the vehicle, then the cloud: {sides}")
        if self.payload is not None and any(s != "vehicle" for s in sides[: self.payload.after]):
            raise ValueError("a payload is what the vehicle steps send")


@dataclass(frozen=True)
class Options:
    """What a run chooses beyond the catalog: the preprocessing implementation and the
    checkpoints read for model keys (the others get random weights)."""

    implementation: str = "cv2"
    #: model key -> the family's record of the weights read (efficientdet: CheckpointInfo)
    weights: Mapping[str, Any] = field(default_factory=dict)


class Builder(Protocol):
    def __call__(
        self,
        catalog: Catalog,
        service: Service,
        config: Configuration,
        source: str,
        options: Options,
    ) -> Pipeline: ...


_BUILDERS: dict[str, Builder] = {}


def register_task(family: str, builder: Builder) -> None:
    """Register the step builder of a task family (models.registry names the family)."""
    if family in _BUILDERS:
        raise ValueError(f"task family {family!r} already has a pipeline builder")
    _BUILDERS[family] = builder


def pipeline(
    catalog: Catalog,
    service: Service,
    config: Configuration,
    source: str,
    options: Options | None = None,
) -> Pipeline:
    """What `config` does for `service` whose frames come from `source` (a frame set's name):
    its ordered steps and its payload. The one place a configuration's data path is written."""
    try:
        builder = _BUILDERS[service.family]
    except KeyError:
        raise ValueError(f"task family {service.family!r} has no pipeline builder") from None
    return builder(catalog, service, config, source, options or Options())


def make_ops(steps: Sequence[Step], device: str = "cpu") -> dict[str, Op]:
    """One runnable op per distinct step (by spec id)."""
    ops: dict[str, Op] = {}
    for step in steps:
        if step.spec.id not in ops:
            ops[step.spec.id] = step.make(device)
    return ops


def run_steps(steps: Sequence[Step], x: Any, ops: Mapping[str, Op]) -> Any:
    """`x` through `steps` in order: what every path (timing inputs, payloads, evaluation)
    runs."""
    for step in steps:
        x = ops[step.spec.id].run(x)
    return x


def fold(pipe: Pipeline, frame: np.ndarray, ops: Mapping[str, Op]) -> Any:
    """All steps of the pipeline over one frame (decoding included, so a model sees decoded
    pixels), restored to the frame's coordinates: what an evaluator scores."""
    return pipe.restore(run_steps(pipe.steps, frame, ops), frame.shape)


def size_bits(x: Any) -> int:
    """Bits of a payload on the wire: an array (or a record with `nbytes`) is sent as its
    bytes, a buffer as itself."""
    return (int(x.nbytes) if hasattr(x, "nbytes") else len(x)) * 8
