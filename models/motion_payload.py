"""What motion prediction moves around: raw agent tracks, the stored road map, and the bytes a
vehicle sends (its agents; the map is stored in the cloud beforehand, paper section 4.2.2).

Both motion models and the scene sources use these records, so they live below all of them.

Track attribute order (last axis of a (N, 11, 10) float32 array), in a world frame, metres,
radians, metres per second:

    0 x, 1 y, 2 z, 3 length, 4 width, 5 height, 6 heading, 7 vx, 8 vy, 9 valid (1.0 or 0.0)

Step 10 is the current time; steps are 0.1 s apart. Agent types are not among the 10 attributes;
they are `AGENT_TYPES` codes carried beside them.

The payload carries everything the cloud reads that the vehicle knows: a 4-byte header (uint16
little-endian agents N and centre agents C), N uint8 agent types, C uint8 indices of the agents
to predict, then the tracks (float32 as they are, or float16); zstd compresses that whole
float32 layout. The header, types and centres add 4 + N + C bytes (0.3% of a raw 29-agent
payload); the authors' payload counted the tracks alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TRACK_ATTRIBUTES = ("x", "y", "z", "length", "width", "height", "heading", "vx", "vy", "valid")
X, Y, Z, LENGTH, WIDTH, HEIGHT, HEADING, VX, VY, VALID = range(len(TRACK_ATTRIBUTES))
HISTORY_STEPS = 11
FUTURE_STEPS = 80
STEP_S = 0.1
#: The Waymo Open Motion Dataset's most agents per scene.
MAX_AGENTS = 128
#: MTR predicts for at most this many centre agents per scene.
MAX_CENTRE_AGENTS = 8
AGENT_TYPES = ("vehicle", "pedestrian", "cyclist")
#: Road-map polyline types (codes are the index).
POLYLINE_TYPES = ("lane", "road_edge", "road_line", "crosswalk")

#: Payload encodings a vehicle can send: float32 bytes as they are, float16 (half the size,
#: ~1 cm at 100 m), zstd of the float32 bytes (lossless).
ENCODINGS = ("float32", "float16", "zstd")
ZSTD_LEVEL = 3
_TRACK_BYTES = {"float32": 4, "float16": 2}


class PayloadError(ValueError):
    """Bytes that do not decode to a vehicle's agents."""


@dataclass(frozen=True, eq=False)
class Agents:
    """What a vehicle sends about its agents."""

    tracks: np.ndarray  # (N, 11, 10) float32
    agent_types: np.ndarray  # (N,) AGENT_TYPES codes
    centre_agents: np.ndarray  # (C,) indices of the agents to predict


@dataclass(frozen=True)
class RoadMap:
    """Polylines packed as one point array: polyline i is `points[starts[i]:starts[i + 1]]`."""

    points: np.ndarray  # (P, 3) float32 x, y, z
    starts: np.ndarray  # (M + 1,) int64, starts[0] == 0, starts[-1] == P
    types: np.ndarray  # (M,) int8 codes into POLYLINE_TYPES

    @property
    def num_polylines(self) -> int:
        return len(self.types)

    def polyline(self, i: int) -> np.ndarray:
        return self.points[self.starts[i] : self.starts[i + 1]]


def road_map_from_polylines(polylines: list[np.ndarray], types: list[int]) -> RoadMap:
    """Pack per-polyline (k, 2 or 3) arrays (z = 0 where absent)."""
    pts = [np.asarray(p, np.float32) for p in polylines]
    pts = [p if p.shape[1] == 3 else np.pad(p, ((0, 0), (0, 1))) for p in pts]
    starts = np.cumsum([0, *(len(p) for p in pts)]).astype(np.int64)
    points = np.concatenate(pts) if pts else np.zeros((0, 3), np.float32)
    return RoadMap(points=points, starts=starts, types=np.asarray(types, np.int8))


_HEADER = np.dtype("<u2")


def serialize_tracks(
    tracks: np.ndarray,
    agent_types: np.ndarray,
    centre_agents: np.ndarray,
    encoding: str = "float32",
) -> bytes:
    """The bytes a vehicle sends for its (N, 11, 10) float32 tracks, their types and the
    agents to predict (layout in the module docstring)."""
    if encoding not in ENCODINGS:
        raise PayloadError(f"unknown track encoding {encoding!r} (known: {', '.join(ENCODINGS)})")
    data = np.ascontiguousarray(tracks, np.float32)
    n, c = len(data), len(centre_agents)
    if len(agent_types) != n or n > MAX_AGENTS or not 0 < c <= min(n, MAX_CENTRE_AGENTS):
        raise PayloadError(f"{n} agents, {len(agent_types)} types, {c} centre agents")
    head = (
        np.array([n, c], _HEADER).tobytes()
        + np.asarray(agent_types, np.uint8).tobytes()
        + np.asarray(centre_agents, np.uint8).tobytes()
    )
    body = data.astype(np.float16) if encoding == "float16" else data
    payload = head + body.tobytes()
    if encoding == "zstd":
        import zstandard

        return zstandard.ZstdCompressor(level=ZSTD_LEVEL).compress(payload)
    return payload


def deserialize_tracks(payload: bytes, encoding: str = "float32") -> Agents:
    """The agents back from `serialize_tracks` bytes, tracks as float32 (N, 11, 10);
    PayloadError for bytes that are not such a payload."""
    if encoding == "zstd":
        import zstandard

        try:
            payload = zstandard.ZstdDecompressor().decompress(
                payload, max_output_size=_most_bytes("float32")
            )
        except zstandard.ZstdError as exc:
            raise PayloadError(f"zstd track payload does not decompress: {exc}") from None
        encoding = "float32"
    if encoding not in _TRACK_BYTES:
        raise PayloadError(f"unknown track encoding {encoding!r} (known: {', '.join(ENCODINGS)})")
    if len(payload) < 4:
        raise PayloadError(f"{len(payload)} bytes: shorter than the 4-byte header")
    n, c = (int(v) for v in np.frombuffer(payload[:4], _HEADER))
    row = HISTORY_STEPS * len(TRACK_ATTRIBUTES) * _TRACK_BYTES[encoding]
    if (
        n > MAX_AGENTS
        or not 0 < c <= min(n, MAX_CENTRE_AGENTS)
        or len(payload) != 4 + n + c + n * row
    ):
        raise PayloadError(
            f"{len(payload)} bytes do not hold the {n} agents and {c} centre agents the header "
            f"names ({4 + n + c + n * row} bytes)"
        )
    types = np.frombuffer(payload, np.uint8, n, 4).astype(np.int8)
    centres = np.frombuffer(payload, np.uint8, c, 4 + n).astype(np.int64)
    if (types >= len(AGENT_TYPES)).any() or (centres >= n).any() or len(set(centres)) != c:
        raise PayloadError("agent types or centre agents out of range")
    dtype = np.float16 if encoding == "float16" else np.float32
    flat = np.frombuffer(payload, dtype, offset=4 + n + c)
    tracks = flat.reshape(n, HISTORY_STEPS, len(TRACK_ATTRIBUTES)).astype(np.float32)
    return Agents(tracks, types, centres)


def _most_bytes(encoding: str) -> int:
    """The largest payload of MAX_AGENTS agents: a bound on what zstd may decompress to."""
    n = MAX_AGENTS
    return (
        4
        + n
        + MAX_CENTRE_AGENTS
        + n * HISTORY_STEPS * len(TRACK_ATTRIBUTES) * _TRACK_BYTES[encoding]
    )
