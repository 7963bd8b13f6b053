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
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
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
from formats.documents import load_json
from formats.errors import FormatError
from formats.tables import check_name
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


def whole_numbers(values: Sequence[Any], what: str, origin: str) -> npt.NDArray[np.int64]:
    """JSON whole numbers (ids, sizes, times) as int64: 1.5, true or "3" is refused, not
    truncated or converted."""
    for value in values:
        if not (
            (type(value) is int and -(2**63) <= value < 2**63)
            or (type(value) is float and value.is_integer() and abs(value) < 2**53)
        ):
            raise EvalInputError(f"{origin}: {what} {value!r} is not a whole number")
    return np.array(values, np.int64).reshape(-1)


def numbers(*values: Any) -> bool:
    """Whether all are JSON numbers (not true, not "0.5": numpy would make 1.0 and 0.5)."""
    return all(type(v) in (int, float) for v in values)


def _texts(values: Sequence[Any], what: str, origin: str) -> list[str]:
    """JSON strings as they are: a number or null where a name belongs is refused."""
    for value in values:
        if type(value) is not str:
            raise EvalInputError(f"{origin}: {what} {value!r} is not a string")
    return list(values)


def _coco_boxes(anns: Sequence[Mapping[str, Any]], origin: str) -> Boxes:
    try:
        bboxes = [a["bbox"] for a in anns]
        for box in bboxes:
            if type(box) is not list or len(box) != 4 or not numbers(*box):
                raise EvalInputError(f"{origin}: bbox {box!r} is not [x, y, width, height]")
        return Boxes(
            whole_numbers([a["image_id"] for a in anns], "annotation image_id", origin),
            whole_numbers([a["category_id"] for a in anns], "annotation category_id", origin),
            np.array(bboxes, np.float64).reshape(-1, 4),
            whole_numbers([a.get("iscrowd", 0) for a in anns], "iscrowd", origin),
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise EvalInputError(f"{origin}: malformed annotation ({exc})") from None


def _coco_document(file: Path) -> tuple[bytes, dict[str, Any]]:
    """The annotations file's bytes and its JSON object (depth-limited: formats.documents)."""
    try:
        raw = file.read_bytes()
    except OSError as exc:
        raise EvalInputError(f"{file}: cannot read ({exc.strerror or exc})") from None
    try:
        doc = load_json(raw, str(file))
    except FormatError as exc:
        raise EvalInputError(f"{exc} (not a COCO annotations file)") from None
    if not isinstance(doc, dict):
        raise EvalInputError(
            f"{file}: not a COCO annotations file (a JSON {type(doc).__name__}, not an object)"
        )
    return raw, doc


def _arrays(doc: Mapping[str, Any], origin: str, *keys: str) -> list[list[Any]]:
    """The document's arrays under `keys` (`annotations` may be absent), of objects."""
    found = []
    for key in keys:
        if key not in doc and key != "annotations":
            raise EvalInputError(f"{origin}: not a COCO annotations file (no {key!r})")
        value = doc.get(key, [])
        if type(value) is not list or any(type(v) is not dict for v in value):
            raise EvalInputError(f"{origin}: {key} is not an array of objects")
        found.append(value)
    return found


def _image_dir(file: Path, images: str | Path | None) -> Path:
    """Where a COCO file's `file_name`s are: `--images`, else the JSON's folder."""
    return Path(images) if images is not None else file.parent


def _service_names(values: Sequence[Any], origin: str) -> list[str]:
    """Image services, each a name `turbo-curves build` accepts (formats.tables)."""
    names = _texts(values, "service", origin)
    for name in dict.fromkeys(names):
        try:
            check_name(name, "service")
        except FormatError as exc:
            raise EvalInputError(f"{origin}: {exc}") from None
    return names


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
    raw, doc = _coco_document(file)
    image_dir = _image_dir(file, images)
    entries, categories, anns = _arrays(doc, origin, "images", "categories", "annotations")
    try:
        cat_ids = whole_numbers([c["id"] for c in categories], "category id", origin).tolist()
        names = _texts([c["name"] for c in categories], "category name", origin)
        columns = [
            whole_numbers([im["id"] for im in entries], "image id", origin).tolist(),
            _service_names([im.get("service", DEFAULT_SERVICE) for im in entries], origin),
            _texts([im.get("segment", "") for im in entries], "segment", origin),
            whole_numbers(
                [im.get("timestamp", im["id"]) for im in entries], "timestamp", origin
            ).tolist(),
            _texts([im["file_name"] for im in entries], "file_name", origin),
            whole_numbers([im["width"] for im in entries], "width", origin).tolist(),
            whole_numbers([im["height"] for im in entries], "height", origin).tolist(),
        ]
    except KeyError as exc:
        raise EvalInputError(f"{origin}: not a COCO annotations file (no {exc})") from None
    if twice := [i for i, n in Counter(cat_ids).items() if n > 1]:
        raise EvalInputError(f"{origin}: category id {twice[0]} given twice")
    cats = tuple(Category(i, n) for i, n in zip(cat_ids, names, strict=True))
    frames = [
        FrameRef(i, service, segment, t, name, w, h, str(image_dir / name))
        for i, service, segment, t, name, w, h in zip(*columns, strict=True)
    ]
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


_WAYMO_KINDS: Mapping[str, Callable[[pa.DataType], bool]] = {
    WAYMO_SEGMENT: lambda t: pa.types.is_string(t) or pa.types.is_large_string(t),
    WAYMO_TIMESTAMP: pa.types.is_integer,
    WAYMO_CAMERA: pa.types.is_integer,
    WAYMO_IMAGE: lambda t: pa.types.is_binary(t) or pa.types.is_large_binary(t),
    WAYMO_BOX_TYPE: pa.types.is_integer,
    **dict.fromkeys(
        (WAYMO_BOX_CX, WAYMO_BOX_CY, WAYMO_BOX_W, WAYMO_BOX_H),
        lambda t: pa.types.is_integer(t) or pa.types.is_floating(t),
    ),
}
"""The Arrow type each Waymo v2 column the reader uses must have (a timestamp stored as a
float or text would otherwise be truncated or crash the reader)."""


def _read(path: Path, columns: Sequence[str], also: Sequence[str] = ()) -> pa.Table:
    """The `columns` of a Waymo component file, each of its type and without nulls; `also`
    are columns read later (the images), checked to be there and of their type now."""
    try:
        schema = pq.read_schema(path)
        missing = [c for c in (*columns, *also) if c not in schema.names]
        if missing:
            raise EvalInputError(f"{path}: missing columns {', '.join(missing)}")
        if wrong := [c for c in (*columns, *also) if not _WAYMO_KINDS[c](schema.field(c).type)]:
            raise EvalInputError(
                f"{path}: column {wrong[0]} is of type {schema.field(wrong[0]).type}"
            )
        table = pq.read_table(path, columns=list(columns))
    except (OSError, pa.ArrowException) as exc:
        raise EvalInputError(f"{path}: not a readable Parquet file ({exc})") from None
    if nulls := [c for c in columns if table.column(c).null_count]:
        raise EvalInputError(f"{path}: missing values in {', '.join(nulls)}")
    return table


def _image_bytes(frames: Sequence[FrameRef]) -> Iterator[tuple[FrameRef, bytes]]:
    """JPEG bytes of Waymo frames, one row group of one file in memory at a time."""
    by_file: dict[str, list[FrameRef]] = {}
    for frame in frames:
        by_file.setdefault(frame.source, []).append(frame)
    for source, wanted in by_file.items():
        pending = sorted(wanted, key=lambda f: f.row)
        try:
            parquet = pq.ParquetFile(source)
            groups = [parquet.metadata.row_group(g).num_rows for g in range(parquet.num_row_groups)]
        except (OSError, pa.ArrowException) as exc:
            raise EvalInputError(f"{source}: not a readable Parquet file ({exc})") from None
        start = 0
        for group, rows in enumerate(groups):
            stop = start + rows
            here = [f for f in pending if f.row < stop]
            if here:
                try:
                    column = parquet.read_row_group(group, columns=[WAYMO_IMAGE])[WAYMO_IMAGE]
                except (OSError, pa.ArrowException, KeyError) as exc:
                    raise EvalInputError(f"{source}: unreadable images ({exc})") from None
                for frame in here:
                    value = column[frame.row - start].as_py()
                    if not isinstance(value, bytes):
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
        table = _read(file, keys, also=[WAYMO_IMAGE])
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


@dataclass(frozen=True)
class Survey:
    """What a dataset holds before any box or pixel is read: its services, and every file
    it reads (the COCO JSON and its images; the Waymo folder's component files), which no
    output may be."""

    services: tuple[str, ...]
    files: tuple[str, ...]


def survey(path: str | Path, images: str | Path | None = None) -> Survey:
    """The services and input files of a COCO JSON file or a Waymo v2 folder."""
    p = Path(path)
    if p.is_dir():
        cameras = set()
        frames = _parquets(p, "camera_image")
        for file in frames:
            cameras |= set(_read(file, [WAYMO_CAMERA]).column(WAYMO_CAMERA).to_pylist())
        services = tuple(s for cam, s in WAYMO_CAMERAS.items() if cam in cameras)
        boxes = sorted((p / "camera_box").glob("*.parquet"))
        return Survey(services, tuple(str(f) for f in (*frames, *boxes)))
    if not p.is_file():
        raise EvalInputError(f"{p}: no such file or folder")
    _, doc = _coco_document(p)
    (entries,) = _arrays(doc, str(p), "images")
    found = _service_names([im.get("service", DEFAULT_SERVICE) for im in entries], str(p))
    try:
        names = _texts([im["file_name"] for im in entries], "file_name", str(p))
    except KeyError as exc:
        raise EvalInputError(f"{p}: not a COCO annotations file (no {exc})") from None
    folder = _image_dir(p, images)
    return Survey(tuple(dict.fromkeys(found)), (str(p), *(str(folder / n) for n in names)))


def list_services(path: str | Path) -> tuple[str, ...]:
    """The services a dataset has frames for, without reading boxes or pixels."""
    return survey(path).services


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
