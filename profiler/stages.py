"""Stages the harness drives, made from pipeline steps: an untimed `prepare` (the step's input,
from the workspace) and the step's own callable as the timed `run`."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from pipelines import Op, Step, make_ops, run_steps
from pipelines.motion import MotionFrame
from profiler.frames import FrameSet
from profiler.scenes import SceneSet

Source = FrameSet | SceneSet
"""What a service is measured on, per its task family: camera frames or motion scenes."""


class Workspace:
    """A memoised "run the prefix" executor: the untimed input of a step for frame i is the
    output of the steps before it, computed once per (source, frame, prefix) and cached, so
    preparing a stage never counts against its time. The prefix of a timed step holds host
    steps only; a result (what travels back) runs a whole chain, its model on the CPU."""

    def __init__(self, sources: Mapping[str, Source]) -> None:
        self.sources = dict(sources)
        self._ops: dict[str, Op] = {}
        self._cache: dict[tuple[str, int, tuple[str, ...]], Any] = {}

    def frame(self, source: str, i: int) -> npt.NDArray[np.uint8] | MotionFrame:
        return self.sources[source].frames[i]

    def output(self, source: str, i: int, steps: Sequence[Step]) -> Any:
        """Frame i of `source` through `steps` (none: the frame itself)."""
        if not steps:
            return self.frame(source, i)
        key = (source, i, tuple(s.spec.id for s in steps))
        if key not in self._cache:
            *before, last = steps
            self._ops.update(make_ops([s for s in steps if s.spec.id not in self._ops]))
            self._cache[key] = run_steps([last], self.output(source, i, before), self._ops)
        return self._cache[key]


@dataclass
class StepStage:
    """A step on the frames it cycles over: `inputs[f]` is (source, frame, prefix) of frame
    number f."""

    ws: Workspace
    run: Callable[[Any], Any]
    inputs: Sequence[tuple[str, int, Sequence[Step]]]

    def prepare(self, frame: int) -> Any:
        source, i, prefix = self.inputs[frame]
        return self.ws.output(source, i, prefix)
