"""Frame sources for ``turbo-profile``: built-in mosaics, image folders and Waymo Parquet files.

Every source yields :class:`FrameSet` objects of RGB uint8 ``(H, W, 3)`` C-contiguous arrays.
Compressed sizes (and so PNG/JPEG stage times) depend on image content, which is why the
built-in set is made of real photographs rather than noise, and why every set carries a
content digest that a profile records.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.resources
import os
import random
import sys
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Protocol

import cv2
import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.parquet as pq

from formats.digest import file_sha256

Frame = npt.NDArray[np.uint8]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".webp")
"""Files a frame folder may hold (matched case-insensitively); other files are ignored."""

WAYMO_CAMERAS: Mapping[int, str] = {
    1: "front",
    2: "front_left",
    3: "front_right",
    4: "side_left",
    5: "side_right",
}
"""Waymo Open Dataset ``CameraName`` enum values -> our service names."""

WAYMO_IMAGE = "[CameraImageComponent].image"
WAYMO_SEGMENT = "key.segment_context_name"
WAYMO_TIMESTAMP = "key.frame_timestamp_micros"
WAYMO_CAMERA = "key.camera_name"

SHARED_FOLDER_NAME = "frames"
"""Name of the one FrameSet built from a single folder given for all services."""

# Natural photographs bundled inside scikit-image (no download): a mix of people, animals,
# objects, outdoor texture and dark-background scenes, so the mosaics compress like camera
# frames do rather than like noise or flat colour. Greyscale ones are expanded to RGB.
_BUILTIN_PHOTOS = (
    "astronaut.png",
    "chelsea.png",
    "coffee.png",
    "rocket.jpg",
    "motorcycle_left.png",
    "motorcycle_right.png",
    "hubble_deep_field.jpg",
    "retina.jpg",
    "ihc.png",
    "camera.png",
    "brick.png",
    "grass.png",
    "gravel.png",
    "coins.png",
    "moon.png",
)
# Largest tile side taken from one photo, so every frame shows several photos.
_MAX_TILE = 640


class FrameError(ValueError):
    """Bad frame input (missing, empty, unreadable, incomplete); the message names the path."""


@dataclass(frozen=True, eq=False)
class FrameSet:
    """Frames measured together; services that share a set share its stages.

    Equality and hashing are by identity (arrays have no truth value), so sets can key dicts
    and be deduplicated with ``set()``; compare content with ``sha256``. The arrays are made
    read-only: one set serves several services and stages, and an in-place edit would
    silently change what the others measure and what ``sha256`` claims.
    """

    kind: ClassVar[str] = "frames"
    name: str
    origin: str
    frames: tuple[Frame, ...]
    files: tuple[str, ...]
    #: Where the frames came from, as profiles record it: `{"kind": "builtin", ...}`,
    #: `{"kind": "folder" | "waymo-v2", "path", "files", "sha256"}` (BUILTIN_NOTE, loaders).
    provenance: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.frames:
            raise FrameError(f"frame set {self.name!r} has no frames: {self.origin}")
        if len(self.files) != len(self.frames):
            raise FrameError(
                f"frame set {self.name!r} has {len(self.frames)} frames but "
                f"{len(self.files)} file labels: {self.origin}"
            )
        for frame, label in zip(self.frames, self.files, strict=True):
            if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
                raise FrameError(
                    f"frame {label} is not RGB uint8 (H, W, 3) but {frame.dtype} "
                    f"{frame.shape}: {self.origin}"
                )
            if not frame.flags.c_contiguous:
                raise FrameError(f"frame {label} is not C-contiguous: {self.origin}")
            frame.flags.writeable = False

    @property
    def stand_in(self) -> bool:
        """Built-in mosaics of sample photos, not driving frames: payload sizes measured on
        them stand in for real ones, and everything built from them says so."""
        return self.origin == "builtin"

    @property
    def n_frames(self) -> int:
        return len(self.frames)

    @property
    def width(self) -> int | None:
        """Common frame width, or None when the frames differ in size."""
        widths = {frame.shape[1] for frame in self.frames}
        return widths.pop() if len(widths) == 1 else None

    @property
    def height(self) -> int | None:
        """Common frame height, or None when the frames differ in size."""
        heights = {frame.shape[0] for frame in self.frames}
        return heights.pop() if len(heights) == 1 else None

    @functools.cached_property
    def sha256(self) -> str:
        """Digest of shapes and bytes of every frame in order: which pixels were measured."""
        digest = hashlib.sha256()
        for frame in self.frames:
            digest.update("x".join(map(str, frame.shape)).encode() + b";")
            digest.update(frame.data)
        return digest.hexdigest()


class Digested(Protocol):
    """A frame or scene set as its digest sees it."""

    @property
    def name(self) -> str: ...

    @property
    def sha256(self) -> str: ...


def frames_digest(frame_sets: Iterable[Digested]) -> str:
    """Digest of all distinct frame sets (by name and content), independent of their order."""
    entries = sorted({f"{fs.name}:{fs.sha256}" for fs in frame_sets})
    return hashlib.sha256("\n".join(entries).encode()).hexdigest()


def _to_rgb(bgr: cv2.typing.MatLike) -> Frame:
    """cv2's BGR uint8 decode result as an RGB frame (typed as uint8 for the checker)."""
    return np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), dtype=np.uint8)


# --- built-in sample set ------------------------------------------------------------------


@functools.cache
def _builtin_photos() -> tuple[Frame, ...]:
    """The bundled photographs as read-only RGB arrays, decoded once per process."""
    data = importlib.resources.files("skimage") / "data"
    photos = []
    for name in _BUILTIN_PHOTOS:
        path = str(data / name)
        bgr = cv2.imread(path, cv2.IMREAD_COLOR)
        if bgr is None:
            raise FrameError(f"cannot read scikit-image's bundled photo: {path}")
        rgb = _to_rgb(bgr)
        rgb.flags.writeable = False
        photos.append(rgb)
    return tuple(photos)


def _mosaic(width: int, height: int, index: int) -> Frame:
    """Fill a width x height canvas with native-resolution photo crops (guillotine packing).

    Each placed crop splits the free rectangle into a strip to its right and one below, so the
    canvas is covered without gaps or resampling. The photo order and crop offsets come from
    ``random.Random(index).random()`` (the one stream Python promises to keep stable), so
    frame ``index`` is the same on every run and differs from the other frames.
    """
    rng = random.Random(index)
    photos = sorted(_builtin_photos(), key=lambda _: rng.random())
    canvas = np.zeros((height, width, 3), np.uint8)
    free = [(0, 0, width, height)]
    placed = 0
    while free:
        x, y, w, h = free.pop()
        if w == 0 or h == 0:
            continue
        photo = photos[placed % len(photos)]
        placed += 1
        ph, pw = photo.shape[:2]
        tw, th = min(pw, w, _MAX_TILE), min(ph, h, _MAX_TILE)
        ox = int(rng.random() * (pw - tw + 1))
        oy = int(rng.random() * (ph - th + 1))
        canvas[y : y + th, x : x + tw] = photo[oy : oy + th, ox : ox + tw]
        free.append((x, y + th, w, h - th))
        free.append((x + tw, y, w - tw, th))
    return canvas


BUILTIN_NOTE = (
    "built-in stand-in frames: mosaics of 15 sample photos (6 greyscale), not driving frames"
)


def _files_provenance(kind: str, path: Path, files: Sequence[Path]) -> dict[str, Any]:
    """The path, how many files were read and one digest over their names and contents."""
    digest = hashlib.sha256()
    for f in files:
        digest.update(f"{f.name}\0{file_sha256(f)}\n".encode())
    return {
        "kind": kind,
        "path": str(path.resolve()),
        "files": len(files),
        "sha256": digest.hexdigest(),
    }


def builtin_frames(
    services: Mapping[str, tuple[int, int]], n_frames: int = 4
) -> dict[str, FrameSet]:
    """Offline sample frames for each service (name -> (width, height)).

    Services of equal resolution map to the same FrameSet (named ``builtin-<W>x<H>``), so
    their encode/decode/preprocess stages are measured once. Deterministic: same call, same
    bytes.
    """
    if n_frames < 1:
        raise FrameError(f"built-in frame count must be at least 1, got {n_frames}: builtin")
    by_size: dict[tuple[int, int], FrameSet] = {}
    result: dict[str, FrameSet] = {}
    for service, (width, height) in services.items():
        if width < 1 or height < 1:
            raise FrameError(f"service {service!r} has no positive size {width}x{height}: builtin")
        if (width, height) not in by_size:
            name = f"builtin-{width}x{height}"
            by_size[width, height] = FrameSet(
                name=name,
                origin="builtin",
                frames=tuple(_mosaic(width, height, i) for i in range(n_frames)),
                files=tuple(f"{name}/mosaic{i}" for i in range(n_frames)),
                provenance={"kind": "builtin", "stand_in": True, "note": BUILTIN_NOTE},
            )
        result[service] = by_size[width, height]
    return result


# --- image folders ------------------------------------------------------------------------


JPEG_START, JPEG_END = b"\xff\xd8", b"\xff\xd9"
LIBJPEG_WARNINGS = ("Corrupt JPEG data", "Premature end of JPEG file")
"""What libjpeg prints (on stderr, and decodes on regardless) for a broken or short stream."""


def _decode_reporting(data: bytes) -> tuple[cv2.typing.MatLike | None, str]:
    """cv2's decode and what its C libraries printed on stderr meanwhile (libjpeg's warnings
    reach no Python API)."""
    with tempfile.TemporaryFile() as captured:
        sys.stderr.flush()
        saved = os.dup(2)
        os.dup2(captured.fileno(), 2)
        try:
            bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        captured.seek(0)
        printed = captured.read().decode(errors="replace")
    others = [line for line in printed.splitlines() if not line.startswith(LIBJPEG_WARNINGS)]
    if others:  # not ours to swallow
        print("\n".join(others), file=sys.stderr)
    return bgr, printed


def decode_image(data: bytes, origin: str, label: str | None = None) -> Frame:
    """An encoded image (PNG, JPEG, BMP, WebP) as an RGB frame; FrameError naming `origin`
    (and the frame's `label` inside it) unless it decodes completely: a JPEG without its
    end-of-image marker, or one libjpeg warns about, would be measured half grey."""
    of = "" if label is None else f" of {label}"
    jpeg = data.startswith(JPEG_START)
    if jpeg and not data.rstrip(b"\0").endswith(JPEG_END):
        raise FrameError(f"truncated JPEG{of} (no end-of-image marker): {origin}")
    if jpeg:
        bgr, printed = _decode_reporting(data)
    else:
        bgr, printed = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), ""
    if bgr is None:
        what = "read or decode image" if label is None else f"decode JPEG{of}"
        raise FrameError(f"cannot {what}: {origin}")
    warning = next(
        (line for line in printed.splitlines() if line.startswith(LIBJPEG_WARNINGS)), None
    )
    if warning is not None:
        raise FrameError(f"corrupt JPEG{of} (libjpeg: {warning.strip()}): {origin}")
    return _to_rgb(bgr)


def _check_max_frames(max_frames: int | None, origin: str) -> None:
    if max_frames is not None and max_frames < 1:
        raise FrameError(f"max_frames must be at least 1, got {max_frames}: {origin}")


def load_directory(path: str | Path, name: str, *, max_frames: int | None = None) -> FrameSet:
    """Images of a folder, sorted by file name, as RGB; ``max_frames`` bounds memory."""
    folder = Path(path)
    _check_max_frames(max_frames, str(folder))
    if not folder.exists():
        raise FrameError(f"frame folder does not exist: {folder}")
    if not folder.is_dir():
        raise FrameError(f"frame folder is not a directory: {folder}")
    entries = sorted(folder.iterdir(), key=lambda p: p.name)
    if not entries:
        raise FrameError(f"frame folder is empty: {folder}")
    images = [p for p in entries if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()]
    if not images:
        raise FrameError(
            f"frame folder has no images ({', '.join('*' + s for s in IMAGE_SUFFIXES)}): {folder}"
        )
    frames = []
    for image in images[:max_frames]:
        try:
            data = image.read_bytes()
        except OSError as exc:
            raise FrameError(f"cannot read or decode image ({exc.strerror}): {image}") from None
        frames.append(decode_image(data, str(image)))
    return FrameSet(
        name=name,
        origin=str(folder),
        frames=tuple(frames),
        files=tuple(p.name for p in images[:max_frames]),
        provenance=_files_provenance("folder", folder, images[:max_frames]),
    )


# --- Waymo Open Dataset v2 ----------------------------------------------------------------


def load_waymo_parquet(path: str | Path, max_frames: int | None = None) -> dict[str, FrameSet]:
    """Camera frames of a Waymo Open Dataset v2 ``camera_image`` Parquet file, per service.

    Frames are ordered by (segment, timestamp) per camera; ``max_frames`` keeps the first of
    each camera. Only the key columns are read in full; JPEG bytes are read one row group at
    a time and only for the rows kept, so a large file costs little memory.
    """
    origin = str(path)
    _check_max_frames(max_frames, origin)
    try:
        parquet = pq.ParquetFile(origin)
    except (OSError, pa.ArrowException) as exc:
        raise FrameError(f"cannot read Parquet file ({exc}): {origin}") from exc
    key_columns = [WAYMO_SEGMENT, WAYMO_TIMESTAMP, WAYMO_CAMERA]
    missing = [c for c in [*key_columns, WAYMO_IMAGE] if c not in parquet.schema_arrow.names]
    if missing:
        raise FrameError(
            f"not a Waymo camera_image file, missing columns {', '.join(missing)}: {origin}"
        )
    keys = parquet.read(columns=key_columns)
    segments = keys.column(WAYMO_SEGMENT).to_pylist()
    timestamps = keys.column(WAYMO_TIMESTAMP).to_pylist()
    cameras = keys.column(WAYMO_CAMERA).to_pylist()
    if None in segments or None in timestamps:
        raise FrameError(f"null {WAYMO_SEGMENT} or {WAYMO_TIMESTAMP} values: {origin}")

    rows_by_service: dict[str, list[int]] = {}
    for row, camera in enumerate(cameras):
        if camera not in WAYMO_CAMERAS:
            raise FrameError(f"unknown camera_name {camera!r} in row {row}: {origin}")
        rows_by_service.setdefault(WAYMO_CAMERAS[camera], []).append(row)
    if not rows_by_service:
        raise FrameError(f"Waymo file has no camera frames: {origin}")
    for service, rows in rows_by_service.items():
        rows.sort(key=lambda r: (segments[r], timestamps[r]))
        rows_by_service[service] = rows[:max_frames]

    wanted = sorted(r for rows in rows_by_service.values() for r in rows)
    images = _read_rows(parquet, wanted, origin)
    result = {}
    provenance = _files_provenance("waymo-v2", Path(path), [Path(path)])
    for service, rows in rows_by_service.items():
        frames, files = [], []
        for row in rows:
            label = f"{segments[row]}/{timestamps[row]}/{service}"
            frames.append(decode_image(images[row], origin, label))
            files.append(label)
        result[service] = FrameSet(
            service, origin, tuple(frames), tuple(files), {**provenance, "rows": len(rows)}
        )
    return {service: result[service] for service in WAYMO_CAMERAS.values() if service in result}


def _read_rows(parquet: pq.ParquetFile, rows: Sequence[int], origin: str) -> dict[int, bytes]:
    """Image bytes of the given (sorted) rows, reading only the row groups that hold them."""
    images: dict[int, bytes] = {}
    start, pending = 0, list(rows)
    for group in range(parquet.metadata.num_row_groups):
        stop = start + parquet.metadata.row_group(group).num_rows
        wanted = [r for r in pending if r < stop]
        if wanted:
            column = parquet.read_row_group(group, columns=[WAYMO_IMAGE]).column(WAYMO_IMAGE)
            for row in wanted:
                value = column[row - start].as_py()
                if value is None:
                    raise FrameError(f"row {row} has no image bytes: {origin}")
                images[row] = value
            pending = pending[len(wanted) :]
        start = stop
    return images


# --- the CLI's --frames -------------------------------------------------------------------


def resolve_frames(
    spec: Sequence[str] | None,
    services: Mapping[str, tuple[int, int]],
    *,
    max_frames: int | None = None,
    builtin_count: int = 4,
) -> dict[str, FrameSet]:
    """Service -> FrameSet for ``--frames``: nothing, ``DIR``, ``SERVICE=DIR``... or ``.parquet``.

    Nothing gives the built-in set; one ``DIR`` one set named ``frames`` for every service;
    ``SERVICE=DIR`` items must cover every requested service; a ``.parquet`` path is a Waymo
    file that must hold every requested service's camera. ``max_frames`` bounds what is read.
    Every frame must be its service's size (``services`` maps names to (width, height)).
    """
    if not spec:
        return builtin_frames(services, builtin_count)
    sets = _resolve_given(spec, services, max_frames)
    for service, fs in sets.items():
        shared = sum(1 for other in sets.values() if other is fs) > 1
        _check_size(service, services[service], fs, shared=shared)
    return sets


def _check_size(service: str, size: tuple[int, int], fs: FrameSet, *, shared: bool) -> None:
    """Every frame must have the service's (H, W): its stages' costs depend on the size."""
    width, height = size
    for frame, label in zip(fs.frames, fs.files, strict=True):
        h, w = frame.shape[:2]
        if (h, w) == (height, width):
            continue
        same = fs.width is not None and fs.height is not None
        what = f"frames in {fs.origin} are" if same else f"frame {label} in {fs.origin} is"
        hint = " (give it its own folder with SERVICE=DIR)" if shared else ""
        raise FrameError(f"{what} {w}x{h}, service {service} is {width}x{height}{hint}")


def _resolve_given(
    spec: Sequence[str], services: Mapping[str, tuple[int, int]], max_frames: int | None
) -> dict[str, FrameSet]:
    if any(not item for item in spec):
        raise FrameError(f"empty --frames entry in {list(spec)}")
    pairs = [pair for pair in map(_split_service, spec) if pair is not None]
    if pairs and len(pairs) != len(spec):
        raise FrameError(f"mix of DIR and SERVICE=DIR in --frames: {', '.join(spec)}")
    if pairs:
        return _per_service(pairs, services, max_frames)
    if len(spec) > 1:
        raise FrameError(
            f"give one DIR or .parquet file, or SERVICE=DIR per service: {', '.join(spec)}"
        )
    (source,) = spec
    if source.lower().endswith(".parquet"):
        by_camera = load_waymo_parquet(source, max_frames)
        absent = [s for s in services if s not in by_camera]
        if absent:
            raise FrameError(f"no frames for service(s) {', '.join(absent)} in: {source}")
        return {service: by_camera[service] for service in services}
    shared = load_directory(source, SHARED_FOLDER_NAME, max_frames=max_frames)
    return dict.fromkeys(services, shared)


def _split_service(item: str) -> tuple[str, str] | None:
    """``SERVICE=DIR`` -> (service, dir); None for a plain path (even one holding '=')."""
    service, sep, folder = item.partition("=")
    if not sep or "/" in service or "\\" in service:
        return None
    return service, folder


def _per_service(
    pairs: Sequence[tuple[str, str]],
    services: Mapping[str, tuple[int, int]],
    max_frames: int | None,
) -> dict[str, FrameSet]:
    folders: dict[str, str] = {}
    for service, folder in pairs:
        if service not in services:
            raise FrameError(
                f"unknown service {service!r} in --frames (expected one of "
                f"{', '.join(services)}): {folder}"
            )
        if not folder:
            raise FrameError(f"no folder after {service}= in --frames")
        if service in folders:
            raise FrameError(f"service {service!r} given twice in --frames: {folder}")
        folders[service] = folder
    missing = [s for s in services if s not in folders]
    if missing:
        given = ", ".join(f"{s}={f}" for s, f in pairs)
        raise FrameError(f"--frames names no folder for service(s) {', '.join(missing)}: {given}")
    # Services given the same folder share one FrameSet (named after its first service), so
    # their stages are measured once, as with the built-in set.
    loaded: dict[Path, FrameSet] = {}
    for service in services:
        key = Path(folders[service]).resolve()
        if key not in loaded:
            loaded[key] = load_directory(folders[service], service, max_frames=max_frames)
    return {service: loaded[Path(folders[service]).resolve()] for service in services}
