"""Pipelines: the one data path per configuration that the profiler times and an evaluator
folds, with decoded pixels reaching the model and detections in original-image pixels."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

import pipelines.detection
from models.catalog import Catalog, Service, load_catalog
from pipelines import Op, Pipeline, StageSpec, Step, fold, make_ops, pipeline, run_steps
from profiler import runner
from profiler.device import resolve_device
from profiler.frames import FrameSet, builtin_frames
from profiler.plan import build_plan
from profiler.stages import Workspace

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "tests" / "data" / "tiny_catalog.toml"


@pytest.fixture(scope="module")
def tiny() -> tuple[Catalog, Service, FrameSet]:
    catalog = load_catalog(TINY)
    frames = builtin_frames({"front": (320, 240)}, 2)["front"]
    return catalog, catalog.services["front"], frames


def _pipe(tiny: tuple[Catalog, Service, FrameSet], config_id: str) -> Pipeline:
    catalog, service, frames = tiny
    config = next(c for c in service.configurations if c.id == config_id)
    return pipeline(catalog, service, config, frames.name)


def _model_input(pipe: Pipeline, frame: np.ndarray) -> np.ndarray:
    """The pixels the model step is handed: every step before it, decoding included."""
    *before, infer = pipe.steps
    assert infer.spec.op == "infer"
    out: np.ndarray = run_steps(before, frame, make_ops(before))
    return out


def test_one_function_says_what_a_configuration_does(tiny):
    src = tiny[2].name
    pipe = _pipe(tiny, "c0-image-jpeg90")
    assert [(s.spec.id, s.side) for s in pipe.steps] == [
        (f"encode/jpeg90/image@{src}", "vehicle"),
        (f"decode/jpeg90/image@{src}", "cloud"),
        (f"preprocess/s192@{src}", "cloud"),
        ("infer/c0", "cloud"),
    ]
    assert pipe.payload is not None and pipe.payload.after == 1
    assert pipe.payload.spec.id == f"payload/jpeg90/image@{src}"
    raw = _pipe(tiny, "c0-input-raw")
    assert [s.side for s in raw.steps] == ["vehicle", "cloud"]
    assert raw.payload is not None and raw.payload.after == 1  # the preprocessed input
    assert _pipe(tiny, "v0-vehicle").payload is None


def test_lossless_configurations_give_one_model_the_same_pixels_and_jpeg_does_not(tiny):
    frame = tiny[2].frames[0]
    lossless = [
        _model_input(_pipe(tiny, f"c0-{p}-{c}"), frame)
        for p in ("image", "input")
        for c in ("raw", "png")
    ]
    for pixels in lossless[1:]:
        assert np.array_equal(pixels, lossless[0])
    assert lossless[0].shape == (192, 192, 3)
    for placement in ("image", "input"):
        jpeg = _model_input(_pipe(tiny, f"c0-{placement}-jpeg90"), frame)
        assert jpeg.shape == lossless[0].shape and not np.array_equal(jpeg, lossless[0])


def test_fold_is_inference_on_the_decoded_pixels_rescaled_to_the_image(tiny):
    pipe = _pipe(tiny, "c0-image-jpeg90")
    frame = tiny[2].frames[1]
    ops = make_ops(pipe.steps)
    infer = pipe.steps[-1].spec.id
    direct = ops[infer].run(_model_input(pipe, frame))
    folded = fold(pipe, frame, ops)
    scale = min(192 / 240, 192 / 320)  # effdet's: min(S/h, S/w), pasted at the top left
    torch.testing.assert_close(folded[..., :4], direct[..., :4] / scale)
    torch.testing.assert_close(folded[..., 4:], direct[..., 4:])


def test_timing_and_evaluation_call_the_same_step_callables(tiny, monkeypatch):
    catalog, _, frames = tiny
    calls: list[int] = []
    real = pipelines.detection.encode

    def spy(array: np.ndarray, codec: Any) -> np.ndarray:
        calls.append(1)
        return real(array, codec)

    monkeypatch.setattr(pipelines.detection, "encode", spy)
    pairs = catalog.select(["front"], "c0-image-png")
    plan = build_plan(catalog, pairs, {"front": frames}, "vehicle")
    sid = f"encode/png/image@{frames.name}"
    assert plan.measured == (sid,)
    ws = Workspace({frames.name: frames})
    stage, labels, _ = runner._build(sid, plan, ws, resolve_device("cpu"))
    assert labels == [(frames.name, 0), (frames.name, 1)]
    timed = stage.run(stage.prepare(1))
    assert len(calls) == 1
    steps = plan.chains[0].pipeline.steps
    evaluated = run_steps(steps[:1], frames.frames[1], make_ops(steps[:1]))
    assert len(calls) == 2 and np.array_equal(timed, evaluated)


def test_the_workspace_runs_each_prefix_once(tiny):
    frames = tiny[2]
    runs: list[str] = []

    def counting(name: str) -> Step:
        def make(_device: str) -> Op:
            return Op(lambda x: runs.append(name) or x + 1)

        return Step(StageSpec(f"count/{name}", "count", frames.name), "vehicle", make)

    a, b = counting("a"), counting("b")
    ws = Workspace({frames.name: frames})
    out = ws.output(frames.name, 0, [a, b])
    assert np.array_equal(out, frames.frames[0] + 2)
    ws.output(frames.name, 0, [a, b])
    ws.output(frames.name, 0, [a])
    assert runs == ["a", "b"]


def test_steps_run_on_the_vehicle_before_the_cloud(tiny):
    step = _pipe(tiny, "c0-input-raw").steps[0]
    cloud = Step(step.spec, "cloud", step.make)
    with pytest.raises(ValueError, match="vehicle, then the cloud"):
        Pipeline((cloud, step), None, lambda x, _shape: x)


def test_reading_a_catalog_imports_no_torch():
    code = (
        "import sys, models.catalog; models.catalog.load_catalog(); print('torch' in sys.modules)"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT, env=env
    )
    assert out.stdout.strip() == "False"


def test_a_task_family_adds_steps_not_branches(tmp_path, monkeypatch):
    """A new family registers what its services declare and its step builder; the plan, the
    workspace and the runner time its steps and size its payload unchanged."""
    from models import registry
    from pipelines import Options, Payload, core
    from profiler.runner import RunSettings, run_plan

    monkeypatch.setattr(registry, "_TASKS", dict(registry._TASKS))
    monkeypatch.setattr(core, "_BUILDERS", dict(core._BUILDERS))
    # the tiny catalog's cloud configurations: the family says which placements and codecs fit
    toy_family = registry.TaskFamily(
        "toy", ("width", "height"), dict, ("image", "input"), ("raw", "png", "jpeg")
    )
    registry.register_task(toy_family)

    def toy(catalog: Catalog, service: Service, config: Any, source: str, _: Options) -> Pipeline:
        def step(op: str, side: str, fn: Any) -> Step:
            return Step(StageSpec(f"{op}@{source}", op, source), side, lambda _d: Op(fn))

        serialize = step("serialize", "vehicle", lambda x: x.tobytes())
        count = step("count", "cloud", len)
        payload = Payload(StageSpec(f"payload/bytes@{source}", "payload", source), 1)
        return Pipeline((serialize, count), payload, lambda n, _shape: n)

    core.register_task("toy", toy)
    text = TINY.read_text().replace("[tasks.detection]", '[tasks.detection]\nfamily = "toy"')
    path = tmp_path / "toy.toml"
    path.write_text(text)
    catalog = load_catalog(path)
    frames = builtin_frames({"front": (32, 24)}, 2)
    plan = build_plan(catalog, catalog.select(["front"], "v0-vehicle"), frames, "all")
    src = frames["front"].name
    # ops the plan knows run in their order (serialize is motion's), others after, by id
    assert plan.measured == (f"serialize@{src}", f"count@{src}")
    run = run_plan(plan, catalog, frames, resolve_device("cpu"), RunSettings(3, 0), progress=False)
    rows = {r["stage_id"]: r for r in run.stages.to_pylist()}
    assert rows[f"serialize@{src}"]["n"] == 3
    assert rows[f"payload/bytes@{src}"]["bits_max"] == 32 * 24 * 3 * 8
