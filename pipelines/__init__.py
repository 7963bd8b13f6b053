"""What each (service, configuration) does: its ordered steps, shared by the profiler (which
times them) and evaluators (which fold them over labelled frames). Start at `pipeline`."""

from pipelines import detection as detection  # registers the detection task family's steps
from pipelines import motion as motion  # registers the motion task family's steps
from pipelines.core import (
    Op,
    Options,
    Payload,
    Pipeline,
    StageSpec,
    Step,
    fold,
    make_ops,
    pipeline,
    register_task,
    run_steps,
    size_bits,
)

__all__ = [
    "Op",
    "Options",
    "Payload",
    "Pipeline",
    "StageSpec",
    "Step",
    "fold",
    "make_ops",
    "pipeline",
    "register_task",
    "run_steps",
    "size_bits",
]
