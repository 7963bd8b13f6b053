"""Evaluator throughput on CPU: frames per second per configuration with a fake fast
detector (colour-blob finder, about a millisecond a frame), and the share of the time spent
scoring (pycocotools, per frame and over the set) versus inference.

Run with `.venv/bin/pytest benchmarks/test_bench_eval.py --benchmark-only -s`.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

import evaluator.api as api
from evaluator.datasets import Shard
from evaluator.plan import plan_request
from evaluator.results import accuracy_rows
from tests.eval_fakes import FakeDetector, write_coco

N_FRAMES = 40
CONFIGS = "ed[12]-*"  # ed1-vehicle + 12 ed2 configurations: 9 evaluated, 4 PNG inherit


class Timed:
    """Wraps a detector and adds its time to a shared clock."""

    spent = 0.0

    def __init__(self, config: str) -> None:
        self.inner = FakeDetector(config)
        self.num_classes = self.inner.num_classes

    def __call__(self, frame):  # type: ignore[no-untyped-def]
        start = time.perf_counter()
        try:
            return self.inner(frame)
        finally:
            Timed.spent += time.perf_counter() - start


def factory(service, config):  # type: ignore[no-untyped-def]
    return Timed(config.id)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    boxes = {
        i: [(1 + k % 2, [8.0 + 30 * k, 10.0 + (i % 7) * 5, 20.0, 24.0]) for k in range(10)]
        for i in range(1, N_FRAMES + 1)
    }
    return write_coco(tmp_path_factory.mktemp("coco"), boxes, size=(320, 240))


def test_frames_per_second_per_configuration(benchmark, dataset: Path, monkeypatch) -> None:
    request = plan_request(
        str(dataset), ["front"], factory="test_bench_eval:factory", configs_glob=CONFIGS
    )
    evaluated = sum(c.evaluated for c in request.configs)
    scoring = {"s": 0.0}
    rows = api.perframe_rows

    def timed_rows(*args, **kwargs):  # type: ignore[no-untyped-def]
        start = time.perf_counter()
        try:
            return rows(*args, **kwargs)
        finally:
            scoring["s"] += time.perf_counter() - start

    monkeypatch.setattr(api, "perframe_rows", timed_rows)

    def run() -> None:
        data = api.evaluate_shard(request, Shard())
        start = time.perf_counter()
        accuracy_rows(data)  # the merge's dataset mAP
        scoring["s"] += time.perf_counter() - start

    Timed.spent, scoring["s"] = 0.0, 0.0
    benchmark.pedantic(run, rounds=3, iterations=1)
    if benchmark.disabled:
        return
    total = benchmark.stats.stats.mean
    inference, score = Timed.spent / 3, scoring["s"] / 3
    fps = N_FRAMES * evaluated / total
    benchmark.extra_info.update(
        frames_per_s_per_config=fps,
        inference_share=inference / total,
        scoring_share=score / total,
        configurations_evaluated=evaluated,
        configurations=len(request.configs),
    )
    print(
        f"\neval: {fps:.0f} frames/s per evaluated configuration ({evaluated} of "
        f"{len(request.configs)} run, the rest inherit); scoring {score / total:.0%}, "
        f"inference {inference / total:.0%}, other (decode, load) "
        f"{1 - (score + inference) / total:.0%}"
    )
