"""Motion scenes for profiling: a synthetic generator and a Parquet loader (docs/scene-format.md).

A scene is what the vehicle knows at one instant: every agent's last 11 states (the tracks that
travel, `models.motion_payload` layout), the road map (stored in the cloud beforehand), which
agents to predict, and the 80 future positions as labels.

Default agent count: a normal distribution of mean 29 and standard deviation 5.3, rounded and
clipped to 1..128, so the P99 payload is ~41.3 agents x 11 x 10 float32 = ~145 kbit, the
authors' 146.2 kbit (P99 of their WOMD scenes). 128 is the Waymo motion data's maximum.
"""

from __future__ import annotations

import functools
import hashlib
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from formats.columns import read_table
from formats.errors import FormatError
from models.motion_payload import (
    AGENT_TYPES,
    FUTURE_STEPS,
    HEADING,
    HEIGHT,
    HISTORY_STEPS,
    LENGTH,
    MAX_AGENTS,
    MAX_CENTRE_AGENTS,
    POLYLINE_TYPES,
    STEP_S,
    TRACK_ATTRIBUTES,
    VALID,
    VX,
    VY,
    RoadMap,
    X,
    Y,
    road_map_from_polylines,
)
from pipelines.motion import MotionFrame, motion_frame


class SceneError(ValueError):
    """A scene file that cannot be used (one line, naming the file)."""


@dataclass(frozen=True)
class Scene:
    """One motion scene (arrays float32 unless said)."""

    tracks: np.ndarray  # (N, 11, 10) history, TRACK_ATTRIBUTES order
    future: np.ndarray  # (N, 80, 2) future x, y (labels; zeros when a file has none)
    road_map: RoadMap
    agent_types: np.ndarray  # (N,) int8 AGENT_TYPES codes
    centre_agents: np.ndarray  # (C,) int64 ascending, 1..8 agents to predict

    @property
    def num_agents(self) -> int:
        return len(self.tracks)


@dataclass(frozen=True)
class SceneConfig:
    """The generator's knobs; the defaults are documented in the module doc."""

    agents_mean: float = 29.0
    agents_sd: float = 5.3
    max_agents: int = MAX_AGENTS
    road_length_m: float = 300.0
    lanes_per_direction: int = 2
    lane_width_m: float = 3.7
    point_spacing_m: float = 1.0
    centre_agents: int = MAX_CENTRE_AGENTS


# --- the synthetic generator -------------------------------------------------------------------

#: per AGENT_TYPES code: (length, width, height) m, speed range m/s, share of agents
_SIZES = ((4.8, 2.0, 1.6), (0.8, 0.8, 1.8), (1.9, 0.7, 1.7))
_SPEEDS = ((0.0, 15.0), (0.5, 1.8), (2.0, 7.0))
_TYPE_SHARES = (0.75, 0.18, 0.07)


def agent_count(rng: np.random.Generator, config: SceneConfig) -> int:
    """One draw of the agent-count distribution."""
    return int(
        np.clip(round(rng.normal(config.agents_mean, config.agents_sd)), 1, config.max_agents)
    )


def _road_network(config: SceneConfig) -> tuple[list[np.ndarray], list[int], list[np.ndarray]]:
    """A four-way crossing of two straight roads: edges, lane lines, lane centres (1 m points).

    Returns (polylines, type codes, lane centres); lanes run in both directions.
    """
    half = config.road_length_m / 2
    s = np.arange(-half, half + 1e-6, config.point_spacing_m)
    lines: list[np.ndarray] = []
    types: list[int] = []
    lanes: list[np.ndarray] = []
    w, k = config.lane_width_m, config.lanes_per_direction
    for angle in (0.0, math.pi / 2):
        axis = np.array([math.cos(angle), math.sin(angle)])
        normal = np.array([-axis[1], axis[0]])
        for side in (-1, 1):
            edge = s[:, None] * axis + side * k * w * normal
            lines.append(edge)
            types.append(POLYLINE_TYPES.index("road_edge"))
            for lane in range(k):
                offset = side * (lane + 0.5) * w
                centre = s[:, None] * axis + offset * normal
                # right-hand traffic: lanes right of the axis run along it
                lanes.append(centre if side < 0 else centre[::-1].copy())
                lines.append(lanes[-1])
                types.append(POLYLINE_TYPES.index("lane"))
            for lane in range(1, k):
                lines.append(s[:, None] * axis + side * lane * w * normal)
                types.append(POLYLINE_TYPES.index("road_line"))
        cross = np.linspace(-k * w, k * w, 2 * int(k * w) + 1)[:, None] * normal
        for at in (-k * w - 2.0, k * w + 2.0):
            lines.append(cross + at * axis)
            types.append(POLYLINE_TYPES.index("crosswalk"))
    return lines, types, lanes


def _kinematics(
    start: np.ndarray, heading: float, speed: float, yaw_rate: float, steps: int
) -> tuple[np.ndarray, np.ndarray]:
    """Constant speed and turn rate from `start` at step 0: positions (steps, 2), headings."""
    h = heading + yaw_rate * STEP_S * np.arange(steps)
    step = speed * STEP_S * np.stack((np.cos(h), np.sin(h)), axis=-1)
    xy = start + np.concatenate((np.zeros((1, 2)), np.cumsum(step[:-1], axis=0)))
    return xy, h


def generate_scene(
    seed: int, config: SceneConfig | None = None, agents: int | None = None
) -> Scene:
    """A deterministic scene for `seed`: agents on lanes (pedestrians beside the road), moving
    at constant speed and turn rate over 11 history + 80 future steps at 10 Hz."""
    c = config or SceneConfig()
    rng = np.random.default_rng(seed)
    n = agent_count(rng, c) if agents is None else agents
    if not 0 < n <= c.max_agents:
        raise ValueError(f"{n} agents (a scene has 1..{c.max_agents})")
    lines, line_types, lanes = _road_network(c)
    types = rng.choice(len(AGENT_TYPES), size=n, p=_TYPE_SHARES).astype(np.int8)
    types[0] = 0  # agent 0 is the self-driving car
    steps = HISTORY_STEPS + FUTURE_STEPS
    tracks = np.zeros((n, HISTORY_STEPS, len(TRACK_ATTRIBUTES)), np.float32)
    future = np.zeros((n, FUTURE_STEPS, 2), np.float32)
    sidewalk = c.lanes_per_direction * c.lane_width_m + 1.5
    for i in range(n):
        lane = lanes[0] if i == 0 else lanes[rng.integers(len(lanes))]
        at = len(lane) // 2 - 40 if i == 0 else int(rng.integers(len(lane) - 1))
        direction = lane[min(at + 1, len(lane) - 1)] - lane[at]
        heading = math.atan2(direction[1], direction[0])
        start = lane[at].copy()
        if types[i] == 1:  # pedestrians walk on the sidewalk, either way
            start += sidewalk * np.array([-math.sin(heading), math.cos(heading)])
            heading += math.pi * int(rng.integers(2))
        lo, hi = _SPEEDS[types[i]]
        speed = float(rng.uniform(lo, hi))
        yaw_rate = float(rng.normal(0.0, 0.03))
        xy, h = _kinematics(start, heading, speed, yaw_rate, steps)
        size = np.array(_SIZES[types[i]]) * rng.uniform(0.9, 1.1, 3)
        hist = slice(0, HISTORY_STEPS)
        tracks[i, :, X] = xy[hist, 0]
        tracks[i, :, Y] = xy[hist, 1]
        tracks[i, :, LENGTH : HEIGHT + 1] = size
        tracks[i, :, HEADING] = h[hist]
        tracks[i, :, VX] = speed * np.cos(h[hist])
        tracks[i, :, VY] = speed * np.sin(h[hist])
        tracks[i, :, VALID] = 1.0
        future[i] = xy[HISTORY_STEPS:]
    late = rng.random(n) < 0.1  # some agents appeared during the history
    late[0] = False
    for j in np.flatnonzero(late):
        tracks[j, : rng.integers(1, HISTORY_STEPS - 1)] = 0.0
    centres = _centre_agents(tracks, c.centre_agents)
    return Scene(
        tracks=tracks,
        future=future,
        road_map=road_map_from_polylines(lines, line_types),
        agent_types=types,
        centre_agents=centres,
    )


def _centre_agents(tracks: np.ndarray, most: int) -> np.ndarray:
    """The agents valid now nearest the self-driving car (agent 0, included), ascending."""
    now = tracks[:, -1]
    dist = np.linalg.norm(now[:, :2] - now[0, :2], axis=-1)
    dist[now[:, VALID] < 0.5] = np.inf
    order = np.argsort(dist, kind="stable")
    return np.sort(order[: min(most, int(np.isfinite(dist).sum()))]).astype(np.int64)


# --- Parquet scenes (docs/scene-format.md) ------------------------------------------------------

_FLOATS = ("x", "y", "z", "length", "width", "height", "heading", "vx", "vy")
SCENE_SCHEMA = pa.schema(
    [
        ("kind", pa.string()),
        ("agent_id", pa.int32()),
        ("step", pa.int16()),
        *((name, pa.float32()) for name in _FLOATS),
        ("valid", pa.bool_()),
        ("agent_type", pa.int8()),
        ("is_centre", pa.bool_()),
        ("polyline_id", pa.int32()),
        ("point", pa.int32()),
        ("polyline_type", pa.int8()),
    ]
)


def scene_table(scene: Scene) -> pa.Table:
    """A scene as one table: "agent" rows (per agent per step 0..90), then "map" rows."""
    n = scene.num_agents
    steps = HISTORY_STEPS + FUTURE_STEPS
    agent = np.repeat(np.arange(n, dtype=np.int32), steps)
    step = np.tile(np.arange(steps, dtype=np.int16), n)
    full = np.zeros((n, steps, len(TRACK_ATTRIBUTES)), np.float32)
    full[:, :HISTORY_STEPS] = scene.tracks
    full[:, HISTORY_STEPS:, :2] = scene.future
    full[:, HISTORY_STEPS:, VALID] = 1.0
    flat = full.reshape(n * steps, -1)
    centre = np.isin(agent, scene.centre_agents) & (step == HISTORY_STEPS - 1)
    rm = scene.road_map
    m = len(rm.points)
    poly = np.repeat(np.arange(rm.num_polylines, dtype=np.int32), np.diff(rm.starts))
    point = np.arange(m, dtype=np.int32) - rm.starts[poly].astype(np.int32)

    def col(name: str, agent_values: np.ndarray | None, map_values: np.ndarray | None) -> pa.Array:
        """Agent values then map values; None: nulls for that kind of row."""
        dtype = SCENE_SCHEMA.field(name).type.to_pandas_dtype()
        parts = [np.zeros(k, dtype) if v is None else v.astype(dtype) for v, k in
                 ((agent_values, len(agent)), (map_values, m))]  # fmt: skip
        mask = np.repeat([agent_values is None, map_values is None], [len(agent), m])
        return pa.array(np.concatenate(parts), type=SCENE_SCHEMA.field(name).type, mask=mask)

    columns = [
        pa.array(np.repeat(["agent", "map"], [len(agent), m])),
        col("agent_id", agent, None),
        col("step", step, None),
        *(
            col(name, flat[:, i], rm.points[:, i] if i < 3 else None)
            for i, name in enumerate(_FLOATS)
        ),
        col("valid", flat[:, VALID] > 0.5, None),
        col("agent_type", np.repeat(scene.agent_types, steps), None),
        col("is_centre", centre, None),
        col("polyline_id", None, poly),
        col("point", None, point),
        col("polyline_type", None, rm.types[poly]),
    ]
    return pa.Table.from_arrays(columns, schema=SCENE_SCHEMA)


def write_scene(path: str | Path, scene: Scene) -> None:
    """Write `scene` as a Parquet scene file, atomically."""
    from formats.atomic import atomic_output

    with atomic_output(path) as tmp:
        pq.write_table(scene_table(scene), tmp)


def load_scene(path: str | Path, max_agents: int = MAX_AGENTS) -> Scene:
    """Read a Parquet scene file; anything unusable raises one-line `SceneError`."""
    where = str(path)
    try:
        table = read_table(path)
    except FormatError as exc:
        raise SceneError(f"scene {where} cannot be read: {exc}") from None
    missing = [name for name in SCENE_SCHEMA.names if name not in table.column_names]
    if missing:
        raise SceneError(f"scene {where} lacks columns: {', '.join(missing)}")
    try:
        table = table.select(SCENE_SCHEMA.names).cast(SCENE_SCHEMA)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as exc:
        raise SceneError(f"scene {where} has columns of the wrong type: {exc}") from None
    data = {name: table.column(name).to_numpy(zero_copy_only=False) for name in table.column_names}
    is_agent = data["kind"] == "agent"
    is_map = data["kind"] == "map"
    if not (is_agent | is_map).all():
        raise SceneError(f"scene {where}: column kind holds values other than 'agent' and 'map'")
    tracks, future, types, centres = _agents(
        where, {k: v[is_agent] for k, v in data.items()}, max_agents
    )
    road_map = _road_map(where, {k: v[is_map] for k, v in data.items()})
    return Scene(tracks, future, road_map, types, centres)


def _finite(values: np.ndarray) -> np.ndarray:
    """Where values are finite as the models take them (float32: 1e300 m is infinite there)."""
    with np.errstate(over="ignore"):
        return np.isfinite(values.astype(np.float32))


def _ints(where: str, values: np.ndarray, name: str) -> np.ndarray:
    if values.dtype == object or np.isnan(values.astype(np.float64)).any():
        raise SceneError(f"scene {where}: column {name} has nulls")
    return values.astype(np.int64)


def _agents(
    where: str, rows: dict[str, np.ndarray], max_agents: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Tracks, future, agent types and centre agents from the "agent" rows."""
    ids = np.unique(_ints(where, rows["agent_id"], "agent_id"))
    n = len(ids)
    if n == 0:
        raise SceneError(f"scene {where} has no agents")
    if n > max_agents:
        raise SceneError(f"scene {where} has {n} agents, more than the maximum {max_agents}")
    xy = np.stack([rows["x"], rows["y"]], axis=1).astype(np.float64)
    if not _finite(xy).all():
        bad = int((~_finite(xy)).any(1).sum())
        raise SceneError(f"scene {where}: {bad} agent rows have NaN or infinite x/y")
    agent = np.searchsorted(ids, rows["agent_id"].astype(np.int64))
    step = _ints(where, rows["step"], "step")
    steps = HISTORY_STEPS + FUTURE_STEPS
    if ((step < 0) | (step >= steps)).any():
        raise SceneError(f"scene {where}: steps must lie in 0..{steps - 1}")
    seen = np.zeros((n, steps), np.int64)
    np.add.at(seen, (agent, step), 1)
    if (seen > 1).any():
        raise SceneError(f"scene {where}: an agent has two rows for one step")
    if not seen[:, :HISTORY_STEPS].all():
        raise SceneError(f"scene {where}: every agent needs rows for steps 0..{HISTORY_STEPS - 1}")
    has_future = seen[:, HISTORY_STEPS:].any()
    if has_future and not seen.all():
        raise SceneError(f"scene {where}: future steps must be given for all agents or none")
    full = np.zeros((n, steps, len(TRACK_ATTRIBUTES)), np.float32)
    for i, name in enumerate(_FLOATS):
        values = rows[name].astype(np.float64)
        if np.isinf(values).any() or not _finite(values[~np.isnan(values)]).all():
            raise SceneError(f"scene {where}: column {name} holds infinite values")
        full[agent, step, i] = np.nan_to_num(values)  # NaN: not measured, 0
    full[agent, step, VALID] = np.asarray(rows["valid"], dtype=bool)
    now = step == HISTORY_STEPS - 1
    types = np.zeros(n, np.int8)
    types[agent[now]] = _ints(where, rows["agent_type"][now], "agent_type")
    if ((types < 0) | (types >= len(AGENT_TYPES))).any():
        raise SceneError(f"scene {where}: agent_type codes must lie in 0..{len(AGENT_TYPES) - 1}")
    centres = np.unique(agent[now & np.asarray(rows["is_centre"] == True)])  # noqa: E712
    if not 0 < len(centres) <= MAX_CENTRE_AGENTS:
        raise SceneError(
            f"scene {where} marks {len(centres)} centre agents at step {HISTORY_STEPS - 1} "
            f"(1..{MAX_CENTRE_AGENTS} needed)"
        )
    future = full[:, HISTORY_STEPS:, :2].copy()
    return full[:, :HISTORY_STEPS].copy(), future, types, centres.astype(np.int64)


def _road_map(where: str, rows: dict[str, np.ndarray]) -> RoadMap:
    """The "map" rows as polylines ordered by polyline_id, points by point."""
    poly = _ints(where, rows["polyline_id"], "polyline_id")
    point = _ints(where, rows["point"], "point")
    xyz = np.stack([rows["x"], rows["y"], rows["z"]], axis=1).astype(np.float64)
    if not _finite(xyz).all():
        raise SceneError(f"scene {where}: map rows have NaN or infinite coordinates")
    order = np.lexsort((point, poly))
    poly, xyz = poly[order], xyz[order]
    _, starts = np.unique(poly, return_index=True)
    types = _ints(where, rows["polyline_type"][order][starts], "polyline_type")
    if ((types < 0) | (types >= len(POLYLINE_TYPES))).any():
        raise SceneError(
            f"scene {where}: polyline_type codes must lie in 0..{len(POLYLINE_TYPES) - 1}"
        )
    return RoadMap(
        points=xyz.astype(np.float32),
        starts=np.append(starts, len(poly)).astype(np.int64),
        types=types.astype(np.int8),
    )


# --- scene sets: what turbo-profile measures motion on ------------------------------------------


@dataclass(frozen=True, eq=False)
class SceneSet:
    """Scenes measured together, as the motion steps take them (`pipelines.motion.MotionFrame`,
    the map already stored the cloud's way): the motion counterpart of a `FrameSet`, with the
    same attributes a profile records (name, origin, n_frames, sha256)."""

    kind: ClassVar[str] = "scenes"
    name: str
    origin: str
    frames: tuple[MotionFrame, ...]
    files: tuple[str, ...]

    def __post_init__(self) -> None:
        if not self.frames:
            raise SceneError(f"scene set {self.name!r} has no scenes: {self.origin}")

    @property
    def n_frames(self) -> int:
        return len(self.frames)

    @property
    def stand_in(self) -> bool:
        """Generated scenes, not recorded driving: payload sizes measured on them stand in for
        real ones, and everything built from them says so."""
        return self.origin.startswith("synthetic")

    @property
    def provenance(self) -> dict[str, Any]:
        """What a profile records of where the scenes came from."""
        if self.stand_in:
            return {"kind": "synthetic", "stand_in": True, "note": self.origin}
        return {"kind": "scene-files", "path": self.origin, "files": len(self.files)}

    @property
    def width(self) -> None:
        return None

    @property
    def height(self) -> None:
        return None

    @functools.cached_property
    def sha256(self) -> str:
        """Digest of every scene's tracks, map, agent types and centre agents, in order."""
        digest = hashlib.sha256()
        for f in self.frames:
            for part in (f.tracks, f.road_map.points, f.road_map.starts, f.road_map.types,
                         f.agent_types, f.centre_agents):  # fmt: skip
                digest.update(f"{part.dtype}{part.shape};".encode())
                digest.update(np.ascontiguousarray(part).data)
        return digest.hexdigest()


def _frame(scene: Scene, centres: int) -> MotionFrame:
    """A scene as the motion steps take it, predicting at most `centres` of its centre agents."""
    return motion_frame(
        scene.tracks, scene.road_map, scene.agent_types, scene.centre_agents[:centres]
    )


def synthetic_scenes(name: str, count: int, seed: int, max_agents: int, centres: int) -> SceneSet:
    """`count` generated scenes, seeds `seed`, `seed + 1`, ...: deterministic."""
    if count < 1:
        raise SceneError(f"synthetic scene count must be at least 1, got {count}")
    config = SceneConfig(max_agents=max_agents, centre_agents=centres)
    seeds = range(seed, seed + count)
    return SceneSet(
        name=name,
        origin=(
            f"synthetic: seeds {seed}..{seed + count - 1}, agents N({config.agents_mean:g}, "
            f"{config.agents_sd:g}) rounded and clipped to 1..{max_agents}"
        ),
        frames=tuple(_frame(generate_scene(s, config), centres) for s in seeds),
        files=tuple(f"{name}/seed{s}" for s in seeds),
    )


def scene_files(path: str | Path) -> list[Path]:
    """A scene file, or the `.parquet` files of a folder (sorted)."""
    p = Path(path)
    if p.is_dir():
        files = sorted(f for f in p.iterdir() if f.suffix.lower() == ".parquet" and f.is_file())
        if not files:
            raise SceneError(f"scene folder {p} holds no .parquet files")
        return files
    if not p.is_file():
        raise SceneError(f"scene path {p} does not exist")
    return [p]


def load_scenes(
    name: str, path: str | Path, max_agents: int, centres: int, max_scenes: int | None = None
) -> SceneSet:
    """The scene files at `path` (one file or a folder of them); SceneError on any bad one."""
    files = scene_files(path)[:max_scenes]
    return SceneSet(
        name=name,
        origin=str(path),
        frames=tuple(_frame(load_scene(f, max_agents), centres) for f in files),
        files=tuple(str(f) for f in files),
    )


def resolve_scenes(
    path: str | Path | None,
    services: Mapping[str, tuple[int, int]],
    *,
    count: int = 8,
    seed: int = 0,
    max_scenes: int | None = None,
) -> dict[str, SceneSet]:
    """Service -> SceneSet for motion services (name -> (most agents, most centre agents)):
    synthetic scenes by default, else the scene files at `path`. Services with equal limits
    share one set (named `scenes`, or `scenes-a<agents>-c<centres>` when limits differ)."""
    limits = sorted(set(services.values()))
    sets = {}
    for agents, centres in limits:
        name = "scenes" if len(limits) == 1 else f"scenes-a{agents}-c{centres}"
        if path is None:
            sets[agents, centres] = synthetic_scenes(name, count, seed, agents, centres)
        else:
            sets[agents, centres] = load_scenes(name, path, agents, centres, max_scenes)
    return {service: sets[limit] for service, limit in services.items()}
