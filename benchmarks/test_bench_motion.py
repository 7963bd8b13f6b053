"""Motion data path on this CPU: MTR forward at 1 centre agent x 64 agents, the input builder,
rasterizing a 128-agent scene for MotionCNN, and track (de)serialization per encoding.

MTR runs on one torch thread (see `one_thread`). Run with
`.venv/bin/pytest benchmarks/test_bench_motion.py --benchmark-only`.
"""

from __future__ import annotations

import pytest
import torch

from models import motioncnn, mtr
from models.motion_payload import ENCODINGS, deserialize_tracks, serialize_tracks
from profiler.scenes import generate_scene


@pytest.fixture(scope="module")
def scene64():
    scene = generate_scene(0, agents=64)
    return scene, mtr.segment_road_map(scene.road_map)


def _report(benchmark, summary: list[str], what: str) -> None:
    if not benchmark.disabled:
        median = benchmark.stats.stats.median
        summary.append(f"{what}: {median * 1e3:.3f} ms median")


@pytest.fixture()
def one_thread():
    """One torch thread: on this shared 2-core machine two threads contend (~15x slower)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_mtr_forward_1x64(benchmark, summary, scene64, one_thread) -> None:
    scene, segments = scene64
    model = mtr.build_mtr(mtr.MTRConfig())
    inputs = mtr.build_mtr_inputs(
        scene.tracks, segments, scene.centre_agents[:1], scene.agent_types
    )

    def forward():
        with torch.inference_mode():
            return model(inputs)

    trajs, _ = benchmark.pedantic(forward, rounds=3, iterations=1, warmup_rounds=1)
    assert trajs.shape == (1, 6, 80, 7)
    _report(benchmark, summary, "MTR forward, 1 centre x 64 agents, CPU, 1 thread")


def test_mtr_inputs_8_centres(benchmark, summary, scene64) -> None:
    scene, segments = scene64
    inputs = benchmark(
        mtr.build_mtr_inputs, scene.tracks, segments, scene.centre_agents, scene.agent_types
    )
    assert inputs.obj_trajs.shape[0] == len(scene.centre_agents)
    _report(benchmark, summary, f"MTR inputs, {len(scene.centre_agents)} centres x 64 agents")


def test_rasterize_128_agents(benchmark, summary) -> None:
    scene = generate_scene(0, agents=128)
    raster = benchmark(motioncnn.rasterize, scene.tracks, scene.road_map, 0)
    assert raster.shape == (25, 224, 224)
    _report(benchmark, summary, "MotionCNN rasterize, 128 agents")


@pytest.mark.parametrize("encoding", ENCODINGS)
@pytest.mark.parametrize("agents", [41, 128])
def test_serialize_tracks(benchmark, summary, encoding: str, agents: int) -> None:
    """The vehicle's step: tracks to bytes."""
    scene = generate_scene(0, agents=agents)
    payload = benchmark(
        serialize_tracks, scene.tracks, scene.agent_types, scene.centre_agents, encoding
    )
    kbit = len(payload) * 8 / 1e3
    _report(benchmark, summary, f"serialize {encoding}, {agents} agents -> {kbit:.1f} kbit")


@pytest.mark.parametrize("encoding", ENCODINGS)
def test_deserialize_tracks(benchmark, summary, encoding: str) -> None:
    """The cloud's step: bytes back to tracks."""
    scene = generate_scene(0, agents=128)
    payload = serialize_tracks(scene.tracks, scene.agent_types, scene.centre_agents, encoding)
    assert benchmark(deserialize_tracks, payload, encoding).tracks.shape == scene.tracks.shape
    _report(benchmark, summary, f"deserialize {encoding}, 128 agents")
