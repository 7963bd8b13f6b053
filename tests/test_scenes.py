"""Motion scenes: the generator (determinism, agent counts, kinematics), Parquet scene files
(round trip, each refusal) and the track payload encodings."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from models.motion_payload import (
    MAX_AGENTS,
    PayloadError,
    deserialize_tracks,
    serialize_tracks,
)
from profiler.scenes import (
    SceneConfig,
    SceneError,
    agent_count,
    generate_scene,
    load_scene,
    scene_table,
    write_scene,
)


def test_generator_is_deterministic_by_seed() -> None:
    a, b, c = generate_scene(7), generate_scene(7), generate_scene(8)
    assert np.array_equal(a.tracks, b.tracks) and np.array_equal(a.future, b.future)
    assert np.array_equal(a.road_map.points, b.road_map.points)
    assert np.array_equal(a.centre_agents, b.centre_agents)
    assert a.tracks.dtype == np.float32 and a.tracks.shape[1:] == (11, 10)
    assert a.future.shape == (a.num_agents, 80, 2)
    assert a.num_agents != c.num_agents or not np.array_equal(a.tracks, c.tracks)


def test_agent_count_default_and_limit() -> None:
    rng = np.random.default_rng(0)
    counts = np.array([agent_count(rng, SceneConfig()) for _ in range(4000)])
    assert counts.min() >= 1 and counts.max() <= MAX_AGENTS == 128
    assert 39 <= np.percentile(counts, 99) <= 44  # the authors' P99 payload: ~41 agents
    crowded = SceneConfig(agents_mean=400.0)
    assert agent_count(rng, crowded) == 128
    assert generate_scene(1, crowded).num_agents == 128
    with pytest.raises(ValueError, match=r"1\.\.128"):
        generate_scene(1, agents=129)


def test_agents_move_at_constant_speed_and_turn_rate() -> None:
    scene = generate_scene(3, agents=60)
    speed = np.hypot(scene.tracks[:, -1, 7], scene.tracks[:, -1, 8])
    path = np.concatenate((scene.tracks[:, -1:, :2], scene.future), axis=1)
    steps = np.linalg.norm(np.diff(path, axis=1), axis=-1)
    assert np.allclose(steps, 0.1 * speed[:, None], atol=1e-3)
    valid = scene.tracks[..., 9] > 0
    heading = scene.tracks[..., 6]
    rate = np.diff(heading, axis=1)[valid[:, 1:] & valid[:, :-1]]
    assert np.abs(rate).max() < 0.05  # plausible yaw rates (< 0.5 rad/s)
    assert valid[:, -1].all() and not valid.all()  # some agents appeared during the history
    vehicles = scene.agent_types == 0
    assert (speed[vehicles] <= 15.0).all() and (speed[~vehicles] <= 7.0).all()
    centres = scene.centre_agents
    assert 1 <= len(centres) <= 8 and centres[0] == 0 and valid[centres, -1].all()


def test_parquet_round_trip(tmp_path: Path) -> None:
    scene = generate_scene(11, agents=40)
    path = tmp_path / "scene.parquet"
    write_scene(path, scene)
    back = load_scene(path)
    for name in ("tracks", "future", "agent_types", "centre_agents"):
        assert np.array_equal(getattr(back, name), getattr(scene, name)), name
    for name in ("points", "starts", "types"):
        assert np.array_equal(getattr(back.road_map, name), getattr(scene.road_map, name)), name


def test_parquet_without_future_loads_with_zero_labels(tmp_path: Path) -> None:
    table = scene_table(generate_scene(2, agents=5))
    history = pc.or_(pc.equal(table["kind"], "map"), pc.less(table["step"], 11))
    path = tmp_path / "history.parquet"
    pq.write_table(table.filter(history), path)
    scene = load_scene(path)
    assert scene.num_agents == 5 and not scene.future.any()


def refusal(tmp_path: Path, table: pa.Table, match: str) -> None:
    path = tmp_path / "bad.parquet"
    pq.write_table(table, path)
    with pytest.raises(SceneError, match=match) as err:
        load_scene(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


def test_parquet_refusals(tmp_path: Path) -> None:
    scene = generate_scene(4, agents=10)
    table = scene_table(scene)
    refusal(tmp_path, table.drop_columns(["vx", "heading"]), "lacks columns: heading, vx")
    x = table["x"].to_numpy(zero_copy_only=False).copy()
    x[3] = np.nan
    nan_x = table.set_column(table.schema.get_field_index("x"), "x", pa.array(x, pa.float32()))
    refusal(tmp_path, nan_x, "1 agent rows have NaN or infinite x/y")
    is_map = (table["kind"].to_numpy(zero_copy_only=False) == "map").nonzero()[0]
    for column, row, value, match in (
        ("x", 3, np.inf, "1 agent rows have NaN or infinite x/y"),
        ("x", 3, 1e300, "1 agent rows have NaN or infinite x/y"),  # infinite in float32
        ("vx", 3, -np.inf, "column vx holds infinite values"),
        ("z", int(is_map[0]), np.inf, "map rows have NaN or infinite coordinates"),
    ):
        values = table[column].to_numpy(zero_copy_only=False).astype(np.float64)
        values[row] = value
        edited = pa.array(values, table.schema.field(column).type, from_pandas=True)
        at = table.schema.get_field_index(column)
        refusal(tmp_path, table.set_column(at, column, edited), match)
    refusal(tmp_path, table.filter(pc.equal(table["kind"], "map")), "has no agents")
    crowded = replace(
        scene,
        tracks=np.concatenate([generate_scene(4, agents=128).tracks] * 2)[:129],
        future=np.zeros((129, 80, 2), np.float32),
        agent_types=np.zeros(129, np.int8),
    )
    refusal(tmp_path, scene_table(crowded), "129 agents, more than the maximum 128")
    refusal(tmp_path, table.filter(pc.not_equal(table["step"], 4)), "steps 0..10")
    no_centre = table.set_column(
        table.schema.get_field_index("is_centre"),
        "is_centre",
        pc.if_else(pc.equal(table["kind"], "agent"), False, None),
    )
    refusal(tmp_path, no_centre, "marks 0 centre agents")
    not_parquet = tmp_path / "text.parquet"
    not_parquet.write_text("x")
    with pytest.raises(SceneError, match="cannot be read"):
        load_scene(not_parquet)


@pytest.mark.parametrize("encoding", ["float32", "float16", "zstd"])
def test_track_payload_round_trip(encoding: str) -> None:
    scene = generate_scene(9, agents=41)
    payload = serialize_tracks(scene.tracks, scene.agent_types, scene.centre_agents, encoding)
    back = deserialize_tracks(payload, encoding)
    tracks = scene.tracks
    assert back.tracks.dtype == np.float32 and back.tracks.shape == tracks.shape
    # everything the cloud reads that the vehicle knows travels: types and centre agents
    assert np.array_equal(back.agent_types, scene.agent_types)
    assert np.array_equal(back.centre_agents, scene.centre_agents)
    extra = 4 + 41 + len(scene.centre_agents)  # header, types, centre indices
    if encoding == "float16":
        assert len(payload) == 41 * 11 * 10 * 2 + extra
        assert np.allclose(back.tracks, tracks, rtol=1e-3, atol=0.1)
    else:
        assert np.array_equal(back.tracks, tracks)
    if encoding == "float32":
        assert len(payload) == 41 * 440 + extra  # 144.7 kbit: the authors' P99 is 146.2
        assert extra / len(payload) < 0.004
    if encoding == "zstd":
        assert len(payload) < tracks.nbytes


def test_track_payload_refusals() -> None:
    scene = generate_scene(1, agents=5)
    good = serialize_tracks(scene.tracks, scene.agent_types, scene.centre_agents)
    with pytest.raises(PayloadError, match="do not hold"):
        deserialize_tracks(good[:-1])
    with pytest.raises(PayloadError, match="shorter than the 4-byte header"):
        deserialize_tracks(b"\0")
    with pytest.raises(PayloadError, match="does not decompress"):
        deserialize_tracks(b"garbage", "zstd")
    with pytest.raises(PayloadError, match="unknown track encoding"):
        serialize_tracks(scene.tracks, scene.agent_types, scene.centre_agents, "lz4")
    bad_centre = bytearray(good)
    bad_centre[4 + 5] = 200  # a centre agent beyond the 5 agents
    with pytest.raises(PayloadError, match="out of range"):
        deserialize_tracks(bytes(bad_centre))
    with pytest.raises(PayloadError, match="centre agents"):
        serialize_tracks(scene.tracks, scene.agent_types, np.arange(0))


@settings(max_examples=200, deadline=None)
@given(
    encoding=st.sampled_from(["float32", "float16", "zstd"]),
    cut=st.integers(0, 2000),
    flips=st.lists(st.tuples(st.integers(0, 10**6), st.integers(0, 7)), max_size=4),
)
def test_a_crafted_payload_decodes_or_is_a_payload_error(
    encoding: str, cut: int, flips: list[tuple[int, int]]
) -> None:
    """Truncations and bit flips of a valid payload: its agents, or PayloadError."""
    scene = generate_scene(4, agents=6)
    data = bytearray(
        serialize_tracks(scene.tracks, scene.agent_types, scene.centre_agents, encoding)
    )
    data = data[: max(len(data) - cut, 0)]
    for pos, bit in flips:
        if data:
            data[pos % len(data)] ^= 1 << bit
    try:
        agents = deserialize_tracks(bytes(data), encoding)
    except PayloadError:
        return
    n = len(agents.tracks)
    assert agents.tracks.shape == (n, 11, 10) and len(agents.agent_types) == n
    assert 0 < len(agents.centre_agents) <= n and (agents.centre_agents < n).all()
