"""Stage sharing: each distinct stage is planned once and chains reference it by side."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import pytest

from models.catalog import load_catalog
from models.efficientdet.checkpoints import CheckpointInfo
from models.tasks import frame_size
from profiler.frames import builtin_frames
from profiler.plan import build_plan

TINY = Path(__file__).parent / "data" / "tiny_catalog.toml"


@pytest.fixture(scope="module")
def default_plan_inputs():
    catalog = load_catalog()
    cameras = [s for s in catalog.services.values() if s.family == "detection"]
    pairs = catalog.select([s.name for s in cameras])
    frames = builtin_frames({s.name: frame_size(s.declared) for s in cameras}, 1)
    return catalog, pairs, frames


def test_chains_of_each_placement(default_plan_inputs):
    catalog, pairs, frames = default_plan_inputs
    plan = build_plan(catalog, pairs, frames, "all")
    chains = {(c.service.name, c.config.id): c for c in plan.chains}
    src = "builtin-1920x1280"
    assert chains["front", "ed1-vehicle"].stages == (
        (f"preprocess/s640@{src}", "vehicle"),
        ("infer/ed1", "vehicle"),
    )
    assert chains["front", "ed4-image-jpeg90"].stages == (
        (f"encode/jpeg90/image@{src}", "vehicle"),
        (f"decode/jpeg90/image@{src}", "cloud"),
        (f"preprocess/s1024@{src}", "cloud"),
        ("infer/ed4", "cloud"),
    )
    assert chains["front", "ed4-input-png"].stages == (
        (f"preprocess/s1024@{src}", "vehicle"),
        (f"encode/png/input1024@{src}", "vehicle"),
        (f"decode/png/input1024@{src}", "cloud"),
        ("infer/ed4", "cloud"),
    )
    assert chains["front", "ed4-image-raw"].stages == (
        (f"preprocess/s1024@{src}", "cloud"),
        ("infer/ed4", "cloud"),
    )
    assert chains["front", "ed4-input-raw"].payload == f"payload/raw/input1024@{src}"
    assert chains["side_left", "ed4-image-raw"].payload == "payload/raw/image@builtin-1920x886"
    assert chains["front", "ed1-vehicle"].payload is None


def test_stages_are_shared_across_models_services_and_sides(default_plan_inputs):
    catalog, pairs, frames = default_plan_inputs
    plan = build_plan(catalog, pairs, frames, "all")
    users = Counter(s for c in plan.chains for s, _ in c.stages)
    src = "builtin-1920x1280"
    # JPEG q90 of the original frame serves all four cloud models on three same-size cameras.
    assert users[f"encode/jpeg90/image@{src}"] == 4 * 3
    # ED4 inference serves all twelve ED4 variants on each of the five cameras.
    assert users["infer/ed4"] == 12 * 5
    assert len(plan.measured) == len(set(plan.measured))
    # One preprocess per input size and frame source, whichever side runs it.
    assert sum(1 for s in plan.measured if s.startswith("preprocess/")) == 5 * 2
    executed, naive = plan.executions(samples=100, warmup=0)
    assert executed == len(plan.measured) * 100
    assert naive / executed > 5


@pytest.mark.parametrize(
    ("role", "present", "absent"),
    [
        ("vehicle", ["encode/", "infer/ed1"], ["decode/", "infer/ed4"]),
        ("cloud", ["decode/", "infer/ed4"], ["encode/", "infer/ed1"]),
    ],
)
def test_role_selects_side(default_plan_inputs, role, present, absent):
    catalog, pairs, frames = default_plan_inputs
    measured = build_plan(catalog, pairs, frames, role).measured
    for prefix in present:
        assert any(s.startswith(prefix) for s in measured)
    for prefix in absent:
        assert not any(s.startswith(prefix) for s in measured)


def test_unknown_role_is_rejected(default_plan_inputs):
    catalog, pairs, frames = default_plan_inputs
    with pytest.raises(ValueError, match="unknown role"):
        build_plan(catalog, pairs, frames, "edge")


def test_tiny_catalog_input_sizes_follow_overrides():
    catalog = load_catalog(TINY)
    frames = builtin_frames({"front": (320, 240), "side": (320, 160)}, 1)
    plan = build_plan(catalog, catalog.select(), frames, "all")
    assert "preprocess/s192@builtin-320x240" in plan.measured
    assert "encode/png/input192@builtin-320x160" in plan.measured


def test_infer_params_name_the_class_count_and_the_weights_by_content(default_plan_inputs):
    catalog, pairs, frames = default_plan_inputs
    plan = build_plan(catalog, pairs, frames, "cloud")
    params = json.loads(plan.specs["infer/ed4"].params_json)
    assert params == {
        "architecture": "tf_efficientdet_d4",
        "input_size": 1024,
        "num_classes": 5,  # the default catalog's: the TURBO authors' 5 Waymo classes
        "weights": "random",
    }
    info = CheckpointInfo("/any/where/ed4.ckpt", "ab" * 32, "lightning", 5, None, "mean-as-std")
    plan = build_plan(catalog, pairs, frames, "cloud", weights={"ed4": info})
    assert json.loads(plan.specs["infer/ed4"].params_json)["weights"] == "ab" * 32
    assert plan.weights == {"ed4": info}


def test_without_a_catalog_class_count_the_weights_decide():
    catalog = load_catalog(TINY)
    frames = builtin_frames({"front": (320, 240), "side": (320, 160)}, 1)
    plan = build_plan(catalog, catalog.select(), frames, "all")
    assert json.loads(plan.specs["infer/c0"].params_json)["num_classes"] == 90
    info = CheckpointInfo("c0.pth", "cd" * 32, "effdet-state-dict", 7, None, None)
    plan = build_plan(catalog, catalog.select(), frames, "all", weights={"c0": info})
    assert json.loads(plan.specs["infer/c0"].params_json)["num_classes"] == 7


def test_executions_of_what_was_measured():
    catalog = load_catalog(TINY)
    frames = builtin_frames({"front": (320, 240), "side": (320, 160)}, 1)
    plan = build_plan(catalog, catalog.select(["front"], "c0-input-*"), frames, "vehicle")
    # three configurations, each preprocessing on the vehicle; two of them also encode
    assert plan.measured == (
        "preprocess/s192@builtin-320x240",
        "encode/jpeg90/input192@builtin-320x240",
        "encode/png/input192@builtin-320x240",
    )
    assert plan.executions(samples=10, warmup=2) == (3 * 12, (3 + 2) * 12)
    # a budget stopped the run in its second stage: the first ran 12 times, the second 7
    runs = {"preprocess/s192@builtin-320x240": 12, "encode/jpeg90/input192@builtin-320x240": 7}
    assert plan.executions_of(runs) == (12 + 7, 3 * 12 + 7)
    assert plan.executions_of({}) == (0, 0)
