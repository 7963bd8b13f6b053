"""CPU thread counts for a run of pipeline steps (the profiler's `--threads`, the evaluator's):
torch's, and for the profiler OpenCV's too, set for the run and restored after it, so an API
caller's process is unchanged."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import cv2
import torch


@contextlib.contextmanager
def torch_threads(threads: int | None) -> Iterator[None]:
    """Torch's intra-op threads set to `threads` (None: left as they are) inside the block."""
    before = torch.get_num_threads()
    if threads is not None:
        if threads < 1:
            raise ValueError(f"torch threads must be at least 1, got {threads}")
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@contextlib.contextmanager
def thread_pools(threads: int | None) -> Iterator[None]:
    """Torch's intra-op and OpenCV's threads both set to `threads` inside the block (None:
    left as they are), restored after: the profiler's `--threads` (or its `--cpus` count)."""
    before = cv2.getNumThreads()
    with torch_threads(threads):
        if threads is not None:
            cv2.setNumThreads(threads)
        try:
            yield
        finally:
            cv2.setNumThreads(before)
