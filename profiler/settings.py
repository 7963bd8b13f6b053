"""How a run measures: sample counts, warm-up, budget, implementation, CPU pinning.

Light (no torch, no OpenCV), so a request is validated before the measuring code is imported.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from profiler.plan import Plan


@dataclass(frozen=True)
class RunSettings:
    samples: int
    warmup: int
    budget_s: float | None = None
    implementation: str = "cv2"
    #: (task family, samples) overrides: a motion model on a CPU may take seconds a run.
    task_samples: tuple[tuple[str, int], ...] = ()

    def stage_samples(self, plan: Plan) -> dict[str, int]:
        """Timed samples per measured stage: its task family's override, else `samples`."""
        override = dict(self.task_samples)
        per: dict[str, int] = {}
        for ch in plan.chains:
            n = override.get(ch.service.family, self.samples)
            for sid, _ in ch.stages:
                per[sid] = max(per.get(sid, 0), n)
        return {sid: per[sid] for sid in plan.measured}

    #: The `--cpus` list the run is pinned to (recorded; the caller pins), or None.
    cpus: str | None = None
