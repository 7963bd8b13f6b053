"""Stages the harness drives, made from pipeline steps: an untimed `prepare` (the step's input,
from the workspace) and the step's own callable as the timed `run`."""

from __future__ import annotations

from collections import OrderedDict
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


CACHE_BYTES = 2 << 30
"""What the workspace keeps of computed inputs (least recently used go first): every input of
a few frames, and of hundreds of full-size frames the ones of the current rounds."""

Key = tuple[str, int, tuple[str, ...]]


def _nbytes(x: Any) -> int:
    """About what a cached value holds (arrays, buffers, records with `nbytes`)."""
    if hasattr(x, "nbytes"):
        return int(x.nbytes)
    if isinstance(x, (bytes, bytearray, memoryview)):
        return len(x)
    return 1 << 20  # an opaque record (a model's inputs): counted as a megabyte


class Workspace:
    """A memoised "run the prefix" executor: the untimed input of a step for frame i is the
    output of the steps before it, computed when needed and cached (up to `cache_bytes`, least
    recently used first out), so preparing a stage never counts against its time. Rounds run
    the stages of a source on the same frame, so one computation serves them all; a timed run's
    output can be `remember`ed for the steps after it. The prefix of a timed step holds host
    steps only; a result (what travels back) runs a whole chain, its model on the CPU."""

    def __init__(self, sources: Mapping[str, Source], cache_bytes: int = CACHE_BYTES) -> None:
        self.sources = dict(sources)
        self._ops: dict[str, Op] = {}
        self._cache: OrderedDict[Key, tuple[Any, int]] = OrderedDict()
        self._bytes = 0
        self._limit = cache_bytes

    def frame(self, source: str, i: int) -> npt.NDArray[np.uint8] | MotionFrame:
        return self.sources[source].frames[i]

    def output(self, source: str, i: int, steps: Sequence[Step]) -> Any:
        """Frame i of `source` through `steps` (none: the frame itself)."""
        if not steps:
            return self.frame(source, i)
        key = (source, i, tuple(s.spec.id for s in steps))
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit[0]
        *before, last = steps
        self._ops.update(make_ops([s for s in steps if s.spec.id not in self._ops]))
        out = run_steps([last], self.output(source, i, before), self._ops)
        self._put(key, out)
        return out

    def remember(self, source: str, i: int, steps: Sequence[Step], out: Any) -> None:
        """`out` is frame i of `source` through `steps` (a timed run's output)."""
        key = (source, i, tuple(s.spec.id for s in steps))
        if key not in self._cache:
            self._put(key, out)

    def _put(self, key: Key, out: Any) -> None:
        size = _nbytes(out)
        self._cache[key] = (out, size)
        self._bytes += size
        while self._bytes > self._limit and len(self._cache) > 1:
            _, (_, dropped) = self._cache.popitem(last=False)
            self._bytes -= dropped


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
