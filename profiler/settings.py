"""How a run measures: sample counts, warm-up, budget, implementation, CPU pinning, adaptive
sampling.

Light (no torch, no OpenCV, no scipy), so a request is validated before the measuring code is
imported; the statistics these settings derive (`checks`, `confidence`) import profiler.stats
when asked for.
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
    #: The `--cpus` list the run is pinned to (recorded; the caller pins), or None.
    cpus: str | None = None
    #: Adaptive sampling: stop a stage at a check where its P99 bound is within this fraction
    #: of its point estimate (None: `samples` per stage).
    precision: float | None = None
    #: Adaptive sampling's most samples per stage (None: profiler.stats.ADAPTIVE_MAX_SAMPLES).
    max_samples: int | None = None
    #: Seed of the rounds' shuffles.
    seed: int = 0

    @property
    def checks(self) -> tuple[int, ...]:
        """Sample counts where an adaptive stage may stop (none without `precision`)."""
        from profiler.stats import ADAPTIVE_MAX_SAMPLES, adaptive_checks

        if self.precision is None:
            return ()
        return adaptive_checks(self.max_samples or ADAPTIVE_MAX_SAMPLES)

    @property
    def confidence(self) -> float:
        """The confidence of each bound, so that the P99 claim holds at P99_CONFIDENCE
        whichever check a stage stops at."""
        from profiler.stats import P99_CONFIDENCE, check_confidence

        checks = self.checks
        return check_confidence(len(checks)) if checks else P99_CONFIDENCE

    def schedule(self, plan: Plan) -> dict[str, tuple[int, bool]]:
        """Per measured stage: its most samples, and whether it stops at checks (adaptive).
        A task family's override is a fixed count; adaptive stages run to the last check (or
        `max_samples` when no check fits under it)."""
        override = dict(self.task_samples)
        checks = self.checks
        adaptive_target = checks[-1] if checks else self.max_samples or self.samples
        per: dict[str, tuple[int, bool]] = {}
        for ch in plan.chains:
            fixed = override.get(ch.service.family)
            for sid, _ in ch.stages:
                if fixed is not None:
                    per.setdefault(sid, (fixed, False))
                elif self.precision is not None:
                    per.setdefault(sid, (adaptive_target, bool(checks)))
                else:
                    per.setdefault(sid, (self.samples, False))
        return {sid: per[sid] for sid in plan.measured}

    def stage_samples(self, plan: Plan) -> dict[str, int]:
        """The most timed samples per measured stage."""
        return {sid: n for sid, (n, _) in self.schedule(plan).items()}
