"""The motion models: MotionCNN (raster, backbone, decoding), MTR (sizes, kNN attention against a
brute-force reference, batch independence, NMS, input layout) and their checkpoint checks."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import TINY_MTR as TINY

from models import motioncnn, mtr
from models.checkpoints import CheckpointError
from models.motion_payload import HISTORY_STEPS, TRACK_ATTRIBUTES, road_map_from_polylines
from models.registry import get_model_config
from profiler.scenes import generate_scene


def n_params(net: torch.nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())


def track(x: float, y: float, heading: float, length: float = 4.0, width: float = 2.0):
    """(11, 10) history of an agent standing at (x, y)."""
    t = np.zeros((HISTORY_STEPS, len(TRACK_ATTRIBUTES)), np.float32)
    t[:] = (x, y, 0.0, length, width, 1.5, heading, 0.0, 0.0, 1.0)
    return t


# --- MotionCNN --------------------------------------------------------------------------------


def test_motioncnn_config_and_registry() -> None:
    config = get_model_config("motioncnn-xception71")
    assert config.family == "motion"
    assert (config.channels, config.num_outputs, config.raster_size) == (25, 966, 224)


@pytest.fixture(scope="module")
def motioncnn_model() -> motioncnn.MotionCNN:
    return motioncnn.build_motioncnn(motioncnn.MotionCNNConfig())


def test_motioncnn_size_and_full_forward(motioncnn_model: motioncnn.MotionCNN) -> None:
    assert abs(n_params(motioncnn_model) - 42.3e6) / 42.3e6 < 0.005
    scene = generate_scene(0)
    raster = motioncnn.rasterize(scene.tracks, scene.road_map, int(scene.centre_agents[0]))
    trajectories, confidences = motioncnn.predict(motioncnn_model, raster)
    assert trajectories.shape == (6, 80, 2)
    assert confidences.shape == (6,)
    assert confidences.sum() == pytest.approx(1.0, abs=1e-5)


def centroid(channel: np.ndarray) -> tuple[float, float]:
    v, u = np.nonzero(channel)
    return float(u.mean()), float(v.mean())


def test_raster_places_agents_and_roads_in_the_target_frame() -> None:
    c = motioncnn.MotionCNNConfig()
    heading = math.pi / 2  # the target faces world +y
    tracks = np.stack([track(10.0, 5.0, heading), track(10.0, 25.0, 0.0)])  # other: 20 m ahead
    tracks[1, :3, -1] = 0.0  # the other agent appears at step 3
    lane = np.array([[5.0, -50.0], [5.0, 80.0]])  # 5 m left of the target, along its heading
    road = road_map_from_polylines([lane], [0])
    raster = motioncnn.rasterize(tracks, road, 0, c)
    assert raster.shape == (25, 224, 224) and raster.dtype == np.uint8
    assert np.array_equal(raster, motioncnn.rasterize(tracks, road, 0, c))
    ppm = c.pixels_per_metre
    assert centroid(raster[3 + 10]) == pytest.approx((112.0, 112.0), abs=0.6)
    assert centroid(raster[14 + 10]) == pytest.approx((112.0 + 20 * ppm, 112.0), abs=0.6)
    # heading-aligned: the target's 4 m length runs along u, the 2 m width along v
    v, u = np.nonzero(raster[13])
    assert np.ptp(u) == pytest.approx(4 * ppm, abs=1.5) and np.ptp(v) == pytest.approx(
        2 * ppm, abs=1.5
    )
    assert not raster[14:17].any() and raster[17].any()  # invalid steps are not drawn
    rows = np.nonzero(raster[0].any(axis=1))[0]
    assert rows.tolist() == [round(112 - 5 * ppm)]  # white lane, horizontal, above the agent
    assert (raster[:3, rows[0]].max(axis=1) == 255).all()


def test_motioncnn_checkpoint_refusals(tmp_path: Path) -> None:
    config = motioncnn.MotionCNNConfig()
    with pytest.raises(CheckpointError, match="does not exist"):
        motioncnn.build_motioncnn(config, checkpoint=tmp_path / "none.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="cannot be read") as err:
        motioncnn.build_motioncnn(config, checkpoint=bad)
    assert "\n" not in str(err.value)


# --- MTR ---------------------------------------------------------------------------------------


def test_mtr_config_size_and_full_forward() -> None:
    config = get_model_config("mtr-waymo")
    assert config.family == "motion"
    model = mtr.build_mtr(config)
    assert abs(n_params(model) - 65.8e6) / 65.8e6 < 0.02
    scene = generate_scene(1, agents=64)
    segments = mtr.segment_road_map(scene.road_map)
    inputs = mtr.build_mtr_inputs(
        scene.tracks, segments, scene.centre_agents[:1], scene.agent_types
    )
    assert inputs.obj_trajs.shape == (1, 64, 11, 29)
    assert inputs.map_polylines.shape == (1, 768, 20, 9)
    with torch.inference_mode():
        trajs, scores = model(inputs)
    assert trajs.shape == (1, 6, 80, 7) and scores.shape == (1, 6)
    assert torch.isfinite(trajs).all() and (scores > 0).all()


def brute_force_layer(
    layer: mtr.LocalEncoderLayer, x: torch.Tensor, pos: torch.Tensor, xyz: torch.Tensor,
    valid: torch.Tensor, k: int,
) -> torch.Tensor:  # fmt: skip
    """The local self-attention layer token by token, with explicit neighbour search."""
    out = torch.zeros_like(x)
    h = layer.heads
    for b in range(x.shape[0]):
        idx = torch.nonzero(valid[b]).flatten()
        for i in idx.tolist():
            dist = ((xyz[b, idx] - xyz[b, i]) ** 2).sum(-1)
            nb = idx[dist.argsort()[:k]]
            q = layer.q(x[b, i] + pos[b, i]).view(h, -1)
            keys = layer.k(x[b, nb] + pos[b, nb]).view(len(nb), h, -1)
            vals = layer.v(x[b, nb]).view(len(nb), h, -1)
            w = torch.softmax((keys * q).sum(-1) / math.sqrt(q.shape[-1]), dim=0)  # (K, H)
            y = layer.norm1(x[b, i] + layer.o((w[..., None] * vals).sum(0).flatten()))
            out[b, i] = layer.norm2(y + layer.ffn(y))
    return out


def test_knn_local_attention_matches_brute_force_with_two_centre_agents() -> None:
    torch.manual_seed(0)
    b, t, d, k = 2, 9, 16, 4
    xyz = torch.randn(b, t, 3) * 10
    valid = torch.ones(b, t, dtype=torch.bool)
    valid[0, [2, 5]] = False
    valid[1, 7] = False
    x, pos = torch.randn(b, t, d), torch.randn(b, t, d)
    layer = mtr.LocalEncoderLayer(d, heads=2, ffn=32).eval()
    idx, real = mtr.knn(xyz, valid, k)
    assert real.all()
    gathered = mtr.gather_tokens(x, idx)
    for e in range(b):
        assert torch.equal(gathered[e], x[e][idx[e]])  # offsets keep elements apart
    with torch.no_grad():
        fast = layer(x, pos, idx, real)
        slow = brute_force_layer(layer, x, pos, xyz, valid, k)
    assert torch.allclose(fast[valid], slow[valid], atol=1e-5)


def test_knn_with_fewer_valid_tokens_than_neighbours() -> None:
    xyz = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [5, 0, 0]]])
    idx, real = mtr.knn(xyz, torch.tensor([[True, True, False]]), 3)
    assert real[0].sum(-1).tolist() == [2, 2, 2]
    assert set(idx[0, 0, :2].tolist()) == {0, 1}


@pytest.fixture(scope="module")
def tiny_scene():
    scene = generate_scene(5, agents=20)
    return scene, mtr.segment_road_map(scene.road_map)


def test_mtr_batch_elements_are_independent(tiny_scene) -> None:
    """Two centre agents in one batch give what each gives alone (per-element index offsets)."""
    scene, segments = tiny_scene
    torch.manual_seed(0)
    model = mtr.build_mtr(TINY)
    centres = scene.centre_agents[:2]
    both = mtr.build_mtr_inputs(scene.tracks, segments, centres, scene.agent_types, config=TINY)
    with torch.inference_mode():
        trajs, scores = model(both)
        for i, centre in enumerate(centres):
            one = mtr.build_mtr_inputs(
                scene.tracks, segments, [centre], scene.agent_types, config=TINY
            )
            t1, s1 = model(one)
            assert torch.allclose(trajs[i], t1[0], atol=1e-4)
            assert torch.allclose(scores[i], s1[0], atol=1e-5)


def test_mtr_checkpoint_round_trip_and_refusals(tmp_path: Path, tiny_scene) -> None:
    scene, segments = tiny_scene
    model = mtr.build_mtr(TINY)
    good = tmp_path / "mtr.pt"
    torch.save(model.state_dict(), good)
    loaded = mtr.build_mtr(TINY, checkpoint=good)
    assert loaded.checkpoint is not None and len(loaded.checkpoint.sha256) == 64
    inputs = mtr.build_mtr_inputs(
        scene.tracks, segments, scene.centre_agents, scene.agent_types, config=TINY
    )
    with torch.inference_mode():
        assert torch.equal(model(inputs)[0], loaded(inputs)[0])
    state = model.state_dict()
    key = next(iter(state))
    cases = {
        "missing": {k: v for k, v in state.items() if k != key},
        "unexpected": {**state, "extra.weight": torch.zeros(1)},
        "shape": {**state, key: torch.zeros(3, 3, 3)},
    }
    for what, broken in cases.items():
        path = tmp_path / f"{what}.pt"
        torch.save(broken, path)
        with pytest.raises(CheckpointError, match="does not fit mtr-tiny") as err:
            mtr.build_mtr(TINY, checkpoint=path)
        assert "\n" not in str(err.value)
    torch.save({"state_dict": [1, 2]}, tmp_path / "list.pt")
    with pytest.raises(CheckpointError, match="no state dict"):
        mtr.build_mtr(TINY, checkpoint=tmp_path / "list.pt")


def test_endpoint_nms_keeps_distant_endpoints_first() -> None:
    ends = torch.tensor([[0.0, 0], [1, 0], [10, 0], [10.5, 0], [30, 0]])
    trajs = torch.zeros(1, 5, 3, 2)
    trajs[0, :, -1] = ends
    scores = torch.tensor([[0.3, 0.25, 0.2, 0.15, 0.1]])
    picked, picked_scores = mtr.endpoint_nms(trajs, scores, modes=4, distance=2.5)
    assert picked[0, :, -1, 0].tolist() == [0.0, 10.0, 30.0, 1.0]  # then the best covered one
    assert picked_scores[0].tolist() == pytest.approx([0.3, 0.2, 0.1, 0.25])


def test_map_attention_mask_takes_base_and_waypoint_polylines() -> None:
    model = mtr.MTR(TINY)
    m = 40
    centres = torch.zeros(1, m, 3)
    centres[0, :, 0] = torch.arange(m, dtype=torch.float32)  # polylines along x at 0..39 m
    valid = torch.ones(1, m, dtype=torch.bool)
    valid[0, 30] = False
    waypoints = torch.tensor([[[[0.0, 0.0]], [[39.0, 0.0]]]])  # (1, 2 queries, 1 step, 2)
    allowed = model.map_attention_mask(centres, valid, waypoints)
    base = set(range(24, 37)) - {30}  # the 12 valid ones nearest (30, 0)
    assert set(torch.nonzero(allowed[0, 0]).flatten().tolist()) == base | set(range(6))
    assert set(torch.nonzero(allowed[0, 1]).flatten().tolist()) == base | set(range(34, 40))


def test_mtr_inputs_layout(tiny_scene) -> None:
    scene, segments = tiny_scene
    tracks = scene.tracks.copy()
    centre = int(scene.centre_agents[0])
    tracks[3, :4, -1] = 0.0  # agent 3 invalid early on
    x = mtr.build_mtr_inputs(tracks, segments, [centre], scene.agent_types, sdc=0)
    f = x.obj_trajs[0]
    me = f[centre, -1]
    assert torch.allclose(me[0:3], torch.zeros(3), atol=1e-4)  # at the origin of its own frame
    assert me[23:25].tolist() == pytest.approx([0.0, 1.0], abs=1e-5)  # heading 0
    assert me[25] >= 0 and abs(float(me[26])) < 1e-3  # velocity points forward
    assert me[6 + int(scene.agent_types[centre])] == 1 and me[9] == 1
    assert f[0, :, 10].eq(1).all()  # the sdc flag
    assert torch.equal(f[centre, :, 11:22], torch.eye(11))
    assert f[centre, :, 22].tolist() == pytest.approx([0.1 * i for i in range(11)])
    assert not f[3, :4].any() and not x.obj_trajs_mask[0, 3, :4].any()
    assert x.map_polylines.shape == (1, 768, 20, 9)
    roads, mask = x.map_polylines[0], x.map_polylines_mask[0]
    assert torch.equal(roads[:, 1:, 7:9][mask[:, 1:]], roads[:, :-1, 0:2][mask[:, 1:]])
    with pytest.raises(ValueError, match="centre agents"):
        mtr.build_mtr_inputs(tracks, segments, np.arange(9), scene.agent_types)


def test_mtr_predictions_return_to_world_frame(tiny_scene) -> None:
    scene, segments = tiny_scene
    model = mtr.build_mtr(TINY)
    x = mtr.build_mtr_inputs(
        scene.tracks, segments, scene.centre_agents, scene.agent_types, config=TINY
    )
    world, scores = mtr.predict(model, x)
    with torch.inference_mode():
        local = model(x)[0][..., :2].numpy()
    pose = x.centre_pose.numpy()
    for i in range(len(pose)):
        c, s = math.cos(pose[i, 2]), math.sin(pose[i, 2])
        back = (world[i] - pose[i, :2]) @ np.array([[c, -s], [s, c]])
        assert np.allclose(back, local[i], atol=1e-3)
    assert world.shape == (len(pose), 6, 80, 2) and scores.shape == (len(pose), 6)
