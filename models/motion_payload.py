"""What motion prediction moves around: raw agent tracks, the stored road map, and the bytes a
vehicle sends (the tracks only; the map is stored in the cloud beforehand, paper section 4.2.2).

Both motion models and the scene sources use these records, so they live below all of them.

Track attribute order (last axis of a (N, 11, 10) float32 array), in a world frame, metres,
radians, metres per second:

    0 x, 1 y, 2 z, 3 length, 4 width, 5 height, 6 heading, 7 vx, 8 vy, 9 valid (1.0 or 0.0)

Step 10 is the current time; steps are 0.1 s apart. Agent types are not among the 10 attributes
(the authors' payload is the tracks alone); they are `AGENT_TYPES` codes carried beside them.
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
    """Track bytes that do not decode to (N, 11, 10) tracks."""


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


def serialize_tracks(tracks: np.ndarray, encoding: str = "float32") -> bytes:
    """The bytes a vehicle sends for (N, 11, 10) float32 tracks."""
    data = np.ascontiguousarray(tracks, np.float32)
    if encoding == "float16":
        return data.astype(np.float16).tobytes()
    if encoding == "zstd":
        import zstandard

        return zstandard.ZstdCompressor(level=ZSTD_LEVEL).compress(data.tobytes())
    if encoding != "float32":
        raise PayloadError(f"unknown track encoding {encoding!r} (known: {', '.join(ENCODINGS)})")
    return data.tobytes()


def deserialize_tracks(payload: bytes, encoding: str = "float32") -> np.ndarray:
    """Tracks back from `serialize_tracks` bytes, as float32 (N, 11, 10)."""
    if encoding == "zstd":
        import zstandard

        try:
            payload = zstandard.ZstdDecompressor().decompress(payload)
        except zstandard.ZstdError as exc:
            raise PayloadError(f"zstd track payload does not decompress: {exc}") from None
        encoding = "float32"
    if encoding not in _TRACK_BYTES:
        raise PayloadError(f"unknown track encoding {encoding!r} (known: {', '.join(ENCODINGS)})")
    row = HISTORY_STEPS * len(TRACK_ATTRIBUTES) * _TRACK_BYTES[encoding]
    if len(payload) % row:
        raise PayloadError(f"{len(payload)} bytes are not a whole number of {row}-byte agents")
    dtype = np.float16 if encoding == "float16" else np.float32
    flat = np.frombuffer(payload, dtype)
    return flat.reshape(-1, HISTORY_STEPS, len(TRACK_ATTRIBUTES)).astype(np.float32)
