"""Labelled frames: a COCO annotations JSON or a Waymo Open Dataset v2 folder.

Both become one `Dataset`: frames (which service, scene and time each belongs to, and where its
pixels are) and ground-truth boxes in COCO form (x, y, w, h in original image pixels), so the
scorer sees one shape whatever the source. Structure is checked over the whole input (unknown
image ids and categories are errors); boxes and image sizes are checked on the frames
selected (`--max-frames`, `--shard`), since a shard of a million-frame set must not read every
image. Boxes are scored as annotated, as the reference scorers (pycocotools) do: one that
reaches outside its image is kept. Boxes that are not boxes (a coordinate not finite, a size
not positive) are skipped with a warning when they are at most `MAX_SKIPPED_SHARE` of the
selected boxes ("a few"); more is an error.
"""

from __future__ import annotations

import hashlib
import io
import json
from collections import Counter
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from evaluator.errors import EvalInputError
from profiler.frames import (
    WAYMO_CAMERA,
    WAYMO_CAMERAS,
    WAYMO_IMAGE,
    WAYMO_SEGMENT,
    WAYMO_TIMESTAMP,
)

Frame = npt.NDArray[np.uint8]

MAX_SKIPPED_SHARE = 0.01
"""Bad boxes skipped with a warning: at most 1% of the selected frames' boxes; more: error."""
DEFAULT_SERVICE = "front"
"""The service of a COCO image without a `service` field (a TURBO extension of COCO)."""

WAYMO_BOX_CX = "[CameraBoxComponent].box.center.x"
WAYMO_BOX_CY = "[CameraBoxComponent].box.center.y"
WAYMO_BOX_W = "[CameraBoxComponent].box.size.x"
WAYMO_BOX_H = "[CameraBoxComponent].box.size.y"
WAYMO_BOX_TYPE = "[CameraBoxComponent].type"
WAYMO_TYPES: Mapping[int, str] = {
    0: "unknown",
    1: "vehicle",
    2: "pedestrian",
    3: "sign",
    4: "cyclist",
}
"""Waymo v2 `CameraBoxComponent.type` (the `Label.Type` enum): the category ids we use, so a
detector's class k is Waymo type k."""


@dataclass(frozen=True)
class Category:
    id: int
    name: str


@dataclass(frozen=True)
class FrameRef:
    """A labelled frame: its COCO image id, service, scene (segment) and time, and where its
    pixels are (an image file, or row `row` of a camera_image Parquet file)."""

    image_id: int
    service: str
    segment: str
    timestamp: int
    label: str
    width: int
    height: int
    source: str
    row: int = -1


@dataclass(frozen=True, eq=False)
class Boxes:
    """Ground-truth boxes, column-wise (a million frames hold tens of millions of boxes)."""

    image_id: npt.NDArray[np.int64]
    category_id: npt.NDArray[np.int64]
    xywh: npt.NDArray[np.float64]
    iscrowd: npt.NDArray[np.int64]

    def __len__(self) -> int:
        return len(self.image_id)

    def take(self, mask: npt.NDArray[np.bool_]) -> Boxes:
        return Boxes(
            self.image_id[mask], self.category_id[mask], self.xywh[mask], self.iscrowd[mask]
        )


@dataclass(frozen=True)
class Skipped:
    """Bad boxes left out of the selected frames, by reason, and how many boxes there were."""

    reasons: Mapping[str, int] = field(default_factory=dict)
    boxes: int = 0

    @property
    def count(self) -> int:
        return sum(self.reasons.values())

    def to_dict(self) -> dict[str, Any]:
        return {"count": self.count, "of_boxes": self.boxes, "reasons": dict(self.reasons)}


@dataclass(frozen=True, eq=False)
class Dataset:
    kind: str
    path: str
    digest: str
    """SHA-256 of the labels (frame keys, boxes, categories) of the whole input, not pixels."""
    categories: tuple[Category, ...]
    frames: tuple[FrameRef, ...]
    boxes: Boxes
    skipped: Skipped = Skipped()
    all_image_ids: frozenset[int] = frozenset()
    """Image ids of the whole input, also those not selected (saved detections name them)."""

    @property
    def services(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(f.service for f in self.frames))

    def coco_truth(self) -> dict[str, Any]:
        """The ground truth as a COCO dataset dict (what pycocotools indexes)."""
        images = [
            {"id": f.image_id, "width": f.width, "height": f.height, "file_name": f.label}
            for f in self.frames
        ]
        anns = [
            {
                "id": i + 1,
                "image_id": int(img),
                "category_id": int(cat),
                "bbox": [float(v) for v in box],
                "area": float(box[2] * box[3]),
                "iscrowd": int(crowd),
            }
            for i, (img, cat, box, crowd) in enumerate(
                zip(
                    self.boxes.image_id,
                    self.boxes.category_id,
                    self.boxes.xywh,
                    self.boxes.iscrowd,
                    strict=True,
                )
            )
        ]
        cats = [{"id": c.id, "name": c.name} for c in self.categories]
        return {"images": images, "annotations": anns, "categories": cats}


@dataclass(frozen=True)
class Shard:
    """Shard `index` of `count`: frame k of the canonical order goes to shard k mod count."""

    index: int = 0
    count: int = 1

    def __post_init__(self) -> None:
        if not (self.count >= 1 and 0 <= self.index < self.count):
            raise EvalInputError(f"shard {self.index}/{self.count}: need 0 <= I < N")

    @classmethod
    def parse(cls, text: str) -> Shard:
        try:
            index, count = (int(part) for part in text.split("/"))
        except ValueError:
            raise EvalInputError(f"shard {text!r}: expected I/N, e.g. 0/4") from None
        return cls(index, count)

    @property
    def name(self) -> str:
        return f"shard-{self.index:05d}-of-{self.count:05d}"


# --- selection and checks -----------------------------------------------------------------


def _canonical(frames: Iterable[FrameRef], services: Sequence[str]) -> list[FrameRef]:
    order = {s: i for i, s in enumerate(services)}
    return sorted(
        frames, key=lambda f: (f.segment, f.timestamp, order.get(f.service, 0), f.image_id)
    )


def select(
    frames: Sequence[FrameRef], services: Sequence[str], max_frames: int | None, shard: Shard
) -> list[FrameRef]:
    """The first `max_frames` of each service (canonical order), then the shard's share."""
    if max_frames is not None and max_frames < 1:
        raise EvalInputError(f"--max-frames must be at least 1, got {max_frames}")
    kept: list[FrameRef] = []
    per_service: Counter[str] = Counter()
    for frame in _canonical(frames, services):
        if max_frames is None or per_service[frame.service] < max_frames:
            per_service[frame.service] += 1
            kept.append(frame)
    return [f for k, f in enumerate(kept) if k % shard.count == shard.index]


def check_boxes(frames: Sequence[FrameRef], boxes: Boxes, origin: str) -> tuple[Boxes, Skipped]:
    """The selected frames' boxes, less the bad ones (error when more than a few). A box
    outside its image is not bad: the annotations say it is there."""
    index = {f.image_id: f for f in frames}
    boxes = boxes.take(np.isin(boxes.image_id, np.fromiter(index, np.int64, len(index))))
    _, _, bw, bh = boxes.xywh.T if len(boxes) else np.zeros((4, 0))
    finite = np.isfinite(boxes.xywh).all(axis=1)
    bad = ~finite | (bw <= 0) | (bh <= 0)
    reasons = {"size not positive": int(bad.sum())} if bad.any() else {}
    skipped = Skipped(reasons, len(boxes))
    if skipped.count > MAX_SKIPPED_SHARE * len(boxes):
        first = int(np.flatnonzero(bad)[0])
        frame = index[int(boxes.image_id[first])]
        raise EvalInputError(
            f"{origin}: {skipped.count} of {len(boxes)} boxes are bad (more than "
            f"{MAX_SKIPPED_SHARE:.0%}), e.g. {boxes.xywh[first].tolist()} on {frame.label} "
            f"({frame.width}x{frame.height}): size not positive"
        )
    return boxes.take(~bad), skipped


def _check_known(
    boxes: Boxes, image_ids: Iterable[int], categories: Iterable[Category], origin: str
) -> None:
    unknown_img = np.setdiff1d(boxes.image_id, np.fromiter(image_ids, np.int64))
    if len(unknown_img):
        raise EvalInputError(
            f"{origin}: {len(unknown_img)} annotated image ids name no image, "
            f"e.g. {int(unknown_img[0])}"
        )
    unknown_cat = np.setdiff1d(boxes.category_id, np.array([c.id for c in categories], np.int64))
    if len(unknown_cat):
        raise EvalInputError(f"{origin}: unknown category ids {unknown_cat.tolist()}")


def _finish(
    kind: str,
    origin: str,
    digest: str,
    categories: tuple[Category, ...],
    frames: list[FrameRef],
    boxes: Boxes,
    all_ids: Iterable[int],
) -> Dataset:
    if not frames:
        raise EvalInputError(f"{origin}: no frames selected")
    kept, skipped = check_boxes(frames, boxes, origin)
    return Dataset(
        kind, origin, digest, categories, tuple(frames), kept, skipped, frozenset(all_ids)
    )


# --- COCO ---------------------------------------------------------------------------------


def _coco_boxes(anns: Sequence[Mapping[str, Any]], origin: str) -> Boxes:
    try:
        xywh = np.array([a["bbox"] for a in anns], np.float64).reshape(-1, 4)
        return Boxes(
            np.array([a["image_id"] for a in anns], np.int64),
            np.array([a["category_id"] for a in anns], np.int64),
            xywh,
            np.array([int(a.get("iscrowd", 0)) for a in anns], np.int64),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise EvalInputError(f"{origin}: malformed annotation ({exc})") from None


def load_coco(
    path: str | Path,
    images: str | Path | None = None,
    *,
    max_frames: int | None = None,
    shard: Shard = Shard(),
) -> Dataset:
    """A COCO annotations JSON; `file_name`s are relative to `images` or the JSON's folder.

    TURBO extension: an image may carry `service`, `segment` (scene) and `timestamp`; without
    them it is service `front`, scene "" and time = its id.
    """
    file = Path(path)
    origin = str(file)
    try:
        raw = file.read_bytes()
        doc = json.loads(raw)
        image_dir = Path(images) if images is not None else file.parent
        cats = tuple(Category(int(c["id"]), str(c["name"])) for c in doc["categories"])
        frames = [
            FrameRef(
                image_id=int(im["id"]),
                service=str(im.get("service", DEFAULT_SERVICE)),
                segment=str(im.get("segment", "")),
                timestamp=int(im.get("timestamp", im["id"])),
                label=str(im["file_name"]),
                width=int(im["width"]),
                height=int(im["height"]),
                source=str(image_dir / im["file_name"]),
            )
            for im in doc["images"]
        ]
        anns = doc.get("annotations", [])
    except OSError as exc:
        raise EvalInputError(f"{origin}: cannot read ({exc.strerror or exc})") from None
    except (ValueError, KeyError, TypeError) as exc:
        raise EvalInputError(f"{origin}: not a COCO annotations file ({exc!r})") from None
    ids = Counter(f.image_id for f in frames)
    if twice := [i for i, n in ids.items() if n > 1]:
        raise EvalInputError(f"{origin}: image id {twice[0]} given twice")
    missing = [f.source for f in frames if not Path(f.source).is_file()]
    if missing:
        raise EvalInputError(f"{origin}: {len(missing)} images missing, e.g. {missing[0]}")
    boxes = _coco_boxes(anns, origin)
    _check_known(boxes, ids, cats, origin)
    chosen = select(frames, list(dict.fromkeys(f.service for f in frames)), max_frames, shard)
    for frame in chosen:
        try:
            with Image.open(frame.source) as im:
                size = im.size
        except OSError:
            raise EvalInputError(f"{origin}: cannot read image {frame.source}") from None
        if size != (frame.width, frame.height):
            raise EvalInputError(
                f"{origin}: {frame.source} is {size[0]}x{size[1]}, the JSON says "
                f"{frame.width}x{frame.height}"
            )
    digest = hashlib.sha256(raw).hexdigest()
    return _finish("coco", origin, digest, cats, chosen, boxes, ids)


# --- Waymo Open Dataset v2 ----------------------------------------------------------------


def _parquets(folder: Path, component: str) -> list[Path]:
    files = sorted((folder / component).glob("*.parquet"))
    if not files:
        raise EvalInputError(f"{folder}: no {component}/*.parquet files")
    return files


def _read(path: Path, columns: Sequence[str]) -> pa.Table:
    try:
        schema = pq.read_schema(path)
        missing = [c for c in columns if c not in schema.names]
        if missing:
            raise EvalInputError(f"{path}: missing columns {', '.join(missing)}")
        return pq.read_table(path, columns=list(columns))
    except (OSError, pa.ArrowException) as exc:
        raise EvalInputError(f"{path}: not a readable Parquet file ({exc})") from None


def _image_bytes(frames: Sequence[FrameRef]) -> Iterator[tuple[FrameRef, bytes]]:
    """JPEG bytes of Waymo frames, one row group of one file in memory at a time."""
    by_file: dict[str, list[FrameRef]] = {}
    for frame in frames:
        by_file.setdefault(frame.source, []).append(frame)
    for source, wanted in by_file.items():
        parquet = pq.ParquetFile(source)
        pending = sorted(wanted, key=lambda f: f.row)
        start = 0
        for group in range(parquet.metadata.num_row_groups):
            stop = start + parquet.metadata.row_group(group).num_rows
            here = [f for f in pending if f.row < stop]
            if here:
                column = parquet.read_row_group(group, columns=[WAYMO_IMAGE]).column(WAYMO_IMAGE)
                for frame in here:
                    value = column[frame.row - start].as_py()
                    if value is None:
                        raise EvalInputError(f"{source}: row {frame.row} has no image bytes")
                    yield frame, value
                pending = pending[len(here) :]
            start = stop


def load_waymo(
    path: str | Path, *, max_frames: int | None = None, shard: Shard = Shard()
) -> Dataset:
    """A Waymo v2 folder: `camera_image/*.parquet` (JPEG per segment, time, camera) and
    `camera_box/*.parquet` (2D boxes by centre and size, with their type).

    Image ids number the frames of all files in (segment, time, camera) order; image sizes
    come from the selected frames' JPEG headers.
    """
    folder = Path(path)
    origin = str(folder)
    if not folder.is_dir():
        raise EvalInputError(f"{origin}: not a folder")
    keys = [WAYMO_SEGMENT, WAYMO_TIMESTAMP, WAYMO_CAMERA]
    digest = hashlib.sha256()
    found: list[tuple[str, int, int, str, int]] = []
    for file in _parquets(folder, "camera_image"):
        table = _read(file, keys)
        digest.update(file.name.encode() + b"\0")
        for row, (seg, ts, cam) in enumerate(
            zip(*(table.column(k).to_pylist() for k in keys), strict=True)
        ):
            if cam not in WAYMO_CAMERAS:
                raise EvalInputError(f"{file}: row {row}: unknown camera_name {cam!r}")
            found.append((str(seg), int(ts), int(cam), str(file), row))
    found.sort()
    frame_ids = {(seg, ts, cam): i + 1 for i, (seg, ts, cam, _, _) in enumerate(found)}
    if len(frame_ids) != len(found):
        raise EvalInputError(f"{origin}: a (segment, timestamp, camera) is given twice")
    digest.update(json.dumps([f[:3] for f in found]).encode())
    frames = [
        FrameRef(
            image_id=frame_ids[seg, ts, cam],
            service=WAYMO_CAMERAS[cam],
            segment=seg,
            timestamp=ts,
            label=f"{seg}/{ts}/{WAYMO_CAMERAS[cam]}",
            width=0,
            height=0,
            source=source,
            row=row,
        )
        for seg, ts, cam, source, row in found
    ]
    box_columns = [*keys, WAYMO_BOX_CX, WAYMO_BOX_CY, WAYMO_BOX_W, WAYMO_BOX_H, WAYMO_BOX_TYPE]
    image_id, category, xywh = [], [], []
    for file in _parquets(folder, "camera_box"):
        table = _read(file, box_columns)
        cols = [table.column(c).to_pylist() for c in box_columns]
        for seg, ts, cam, cx, cy, w, h, kind in zip(*cols, strict=True):
            key = (str(seg), int(ts), int(cam))
            if key not in frame_ids:
                raise EvalInputError(
                    f"{file}: a box names no camera image: segment {seg}, time {ts}, camera {cam}"
                )
            if kind not in WAYMO_TYPES:
                raise EvalInputError(f"{file}: unknown box type {kind!r}")
            image_id.append(frame_ids[key])
            category.append(int(kind))
            xywh.append((cx - w / 2, cy - h / 2, w, h))
        digest.update(file.name.encode() + b"\0" + json.dumps(cols).encode())
    boxes = Boxes(
        np.array(image_id, np.int64),
        np.array(category, np.int64),
        np.array(xywh, np.float64).reshape(-1, 4),
        np.zeros(len(image_id), np.int64),
    )
    chosen = select(frames, list(WAYMO_CAMERAS.values()), max_frames, shard)
    sizes = {}
    for frame, data in _image_bytes(chosen):
        try:
            with Image.open(io.BytesIO(data)) as im:
                sizes[frame.image_id] = im.size
        except OSError:
            raise EvalInputError(
                f"{frame.source}: cannot decode the JPEG of {frame.label}"
            ) from None
    chosen = [replace(f, width=sizes[f.image_id][0], height=sizes[f.image_id][1]) for f in chosen]
    cats = tuple(Category(k, v) for k, v in sorted(WAYMO_TYPES.items()))
    return _finish("waymo-v2", origin, digest.hexdigest(), cats, chosen, boxes, frame_ids.values())


def load_dataset(
    path: str | Path,
    images: str | Path | None = None,
    *,
    max_frames: int | None = None,
    shard: Shard = Shard(),
) -> Dataset:
    """A COCO JSON file or a Waymo v2 folder, by what `path` is."""
    p = Path(path)
    if p.is_dir():
        if images is not None:
            raise EvalInputError("--images applies to a COCO annotations file, not a Waymo folder")
        return load_waymo(p, max_frames=max_frames, shard=shard)
    if not p.is_file():
        raise EvalInputError(f"{p}: no such file or folder")
    return load_coco(p, images, max_frames=max_frames, shard=shard)


def list_services(path: str | Path) -> tuple[str, ...]:
    """The services a dataset has frames for, without reading boxes or pixels."""
    p = Path(path)
    if p.is_dir():
        cameras = set()
        for file in _parquets(p, "camera_image"):
            cameras |= set(_read(file, [WAYMO_CAMERA]).column(WAYMO_CAMERA).to_pylist())
        return tuple(s for cam, s in WAYMO_CAMERAS.items() if cam in cameras)
    try:
        images = json.loads(p.read_bytes())["images"]
        return tuple(dict.fromkeys(str(im.get("service", DEFAULT_SERVICE)) for im in images))
    except OSError as exc:
        raise EvalInputError(f"{p}: cannot read ({exc.strerror or exc})") from None
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise EvalInputError(f"{p}: not a COCO annotations file ({exc!r})") from None


def iter_pixels(frames: Sequence[FrameRef]) -> Iterator[tuple[FrameRef, Frame]]:
    """RGB uint8 (H, W, 3) pixels of each frame (Waymo files read row group by row group)."""
    files = [f for f in frames if f.row < 0]
    for frame in files:
        bgr = cv2.imread(frame.source, cv2.IMREAD_COLOR)
        if bgr is None:
            raise EvalInputError(f"cannot read or decode image: {frame.source}")
        yield frame, np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    for frame, data in _image_bytes([f for f in frames if f.row >= 0]):
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise EvalInputError(f"{frame.source}: cannot decode the JPEG of {frame.label}")
        yield frame, np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
