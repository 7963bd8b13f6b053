"""Evaluator throughput on CPU: frames per second per evaluated configuration, and the share
of the time spent scoring (pycocotools, per frame and over the set) versus the detectors.

Two detectors: a fake fast one (colour-blob finder, about a millisecond a frame: what the
evaluator itself costs), and the default pipelines fold on a tiny EfficientDet-D0
(tests/data/tiny_catalog.toml: input 128 on the vehicle, 192 in the cloud; random weights),
whose detector time is split into the network (`predict`) and the rest of the data path
(preprocess, encode, decode, restore).

Run with `.venv/bin/pytest benchmarks/test_bench_eval.py --benchmark-only -s`.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

import evaluator.api as api
import evaluator.fold as fold
import models.efficientdet.detector as detector_module
from evaluator.datasets import Shard
from evaluator.plan import Request, plan_request
from evaluator.results import accuracy_rows
from tests.eval_fakes import FakeDetector, write_coco

N_FRAMES = 40
CONFIGS = "ed[12]-*"  # ed1-vehicle + 12 ed2 configurations: 11 evaluated, 2 PNG inherit
TINY = Path(__file__).resolve().parents[1] / "tests" / "data" / "tiny_catalog.toml"
FOLD_FRAMES = 8


def factory(service, config):  # type: ignore[no-untyped-def]
    return FakeDetector(config.id)


def _timed(monkeypatch: pytest.MonkeyPatch, owner: Any, name: str, clock: dict[str, float]) -> None:
    """Replace `owner.name` by a wrapper that adds its time to `clock[name]`."""
    inner: Callable[..., Any] = getattr(owner, name)
    clock[name] = 0.0

    @functools.wraps(inner)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        try:
            return inner(*args, **kwargs)
        finally:
            clock[name] += time.perf_counter() - start

    monkeypatch.setattr(owner, name, wrapper)


def _throughput(
    benchmark: Any, monkeypatch: pytest.MonkeyPatch, request: Request, n_frames: int, rounds: int
) -> dict[str, float]:
    """Evaluate the request's shard `rounds` times (plus the merge's dataset mAP) and return
    frames/s per evaluated configuration and each clock's share of the time."""
    clock: dict[str, float] = {}
    _timed(monkeypatch, api, "perframe_rows", clock)
    _timed(monkeypatch, FakeDetector, "__call__", clock)
    _timed(monkeypatch, fold.FoldDetector, "__call__", clock)
    _timed(monkeypatch, detector_module, "predict", clock)
    merge = {"s": 0.0}

    def run() -> None:
        data = api.evaluate_shard(request, Shard())
        start = time.perf_counter()
        accuracy_rows(data)
        merge["s"] += time.perf_counter() - start

    benchmark.pedantic(run, rounds=rounds, iterations=1)
    if benchmark.disabled:
        return {}
    total = benchmark.stats.stats.mean * rounds
    evaluated = sum(c.evaluated for c in request.configs)
    shares = {
        "frames_per_s_per_config": n_frames * evaluated * rounds / total,
        "scoring_share": (clock["perframe_rows"] + merge["s"]) / total,
        "detector_share": clock["__call__"] / total,
        "network_share": clock["predict"] / total,
        "configurations_evaluated": evaluated,
        "configurations": len(request.configs),
    }
    benchmark.extra_info.update(shares)
    return shares


def _report(label: str, s: dict[str, float]) -> None:
    if s:
        print(
            f"\n{label}: {s['frames_per_s_per_config']:.1f} frames/s per evaluated "
            f"configuration ({s['configurations_evaluated']} of {s['configurations']} run, the "
            f"rest inherit); scoring {s['scoring_share']:.0%}, detector "
            f"{s['detector_share']:.0%} (network {s['network_share']:.0%}), other (frame "
            f"decode, load) {1 - s['scoring_share'] - s['detector_share']:.0%}"
        )


def _coco(folder: Path, n: int) -> Path:
    boxes = {
        i: [(1 + k % 2, [8.0 + 30 * k, 10.0 + (i % 7) * 5, 20.0, 24.0]) for k in range(10)]
        for i in range(1, n + 1)
    }
    return write_coco(folder, boxes, size=(320, 240))


def test_frames_per_second_per_configuration(
    benchmark: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    dataset = _coco(tmp_path, N_FRAMES)
    request = plan_request(
        str(dataset), ["front"], factory="test_bench_eval:factory", configs_glob=CONFIGS
    )
    _report("eval (fake detector)", _throughput(benchmark, monkeypatch, request, N_FRAMES, 3))


def test_frames_per_second_with_the_fold_on_a_tiny_efficientdet(
    benchmark: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, one_torch_thread: None
) -> None:
    dataset = _coco(tmp_path, FOLD_FRAMES)
    request = plan_request(str(dataset), ["front"], catalog_path=str(TINY))
    api.evaluate_shard(request, Shard(0, FOLD_FRAMES))  # warm-up: build the models once
    shares = _throughput(benchmark, monkeypatch, request, FOLD_FRAMES, 1)
    _report("eval (pipelines fold, tiny EfficientDet-D0, random weights)", shares)
