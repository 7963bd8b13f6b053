"""Shard outputs, their merge, and the two files a run writes (docs/accuracy-format.md).

A shard is a folder written atomically (`shard-IIIII-of-NNNNN/`): `frames.parquet` (per-frame
accuracy of its frames), `detections.parquet` (what each evaluated configuration detected)
and `boxes.parquet` (the ground truth of its frames). Dataset mAP ranks detections across
frames, so it cannot be averaged from shards: the merge re-scores the union of every shard's
detections against the union of their ground truth, and so equals a single run.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from evaluator.datasets import Boxes, Category, Dataset, FrameRef, Shard, Skipped
from evaluator.errors import EvalInputError
from evaluator.scoring import DET_COLUMNS, FRAME_METRIC, METRIC, Detections, Scorer, library
from evaluator.storage import (
    ACCURACY_SCHEMA,
    ACCURACY_TABLE_KIND,
    AccuracyRow,
    read_meta,
    write_parquet,
)
from formats.columns import check_types, read_table
from formats.documents import Each, Maybe, OrNull, Shape, check_shape
from formats.errors import FormatError

SHARD_KIND = "eval-shard"
PERFRAME_KIND = "per-frame-accuracy"

PERFRAME_SCHEMA = pa.schema(
    [
        ("service", pa.string()),
        ("config", pa.string()),
        ("image_id", pa.int64()),
        ("segment", pa.string()),
        ("timestamp", pa.int64()),
        ("label", pa.string()),
        ("width", pa.int32()),
        ("height", pa.int32()),
        ("accuracy", pa.float64()),
        ("n_truth", pa.int32()),
        ("n_detections", pa.int32()),
        ("evaluated_as", pa.string()),
    ]
)
DETECTION_SCHEMA = pa.schema(
    [("service", pa.string()), ("config", pa.string())]
    + [(c, pa.int64() if c in ("image_id", "category_id") else pa.float64()) for c in DET_COLUMNS]
)
BOX_SCHEMA = pa.schema(
    [
        ("image_id", pa.int64()),
        ("category_id", pa.int64()),
        ("x", pa.float64()),
        ("y", pa.float64()),
        ("w", pa.float64()),
        ("h", pa.float64()),
        ("iscrowd", pa.int64()),
    ]
)
_FILES = ("frames.parquet", "detections.parquet", "boxes.parquet")


@dataclass(frozen=True, eq=False)
class ShardData:
    """One shard's (or the merged run's) frames, detections and ground truth."""

    meta: Mapping[str, Any]
    frames: pa.Table
    detections: pa.Table
    boxes: pa.Table


def perframe_rows(
    dataset: Dataset,
    evaluated: Mapping[tuple[str, str], Detections],
    configs: Sequence[tuple[str, str, str]],
    scorer: Scorer,
) -> pa.Table:
    """One row per (service, configuration, frame): `configs` are (service, config,
    evaluated_as); an inheriting configuration repeats its representative's scores."""
    n_truth = dict(zip(*np.unique(dataset.boxes.image_id, return_counts=True), strict=True))
    scored: dict[tuple[str, str], list[tuple[float, int]]] = {}
    frames_of: dict[str, list[FrameRef]] = {}
    for frame in dataset.frames:
        frames_of.setdefault(frame.service, []).append(frame)
    for (service, config), dets in evaluated.items():
        results = scorer.results(dets, f"{service}/{config}")
        counts = dict(zip(*np.unique(dets[:, 0].astype(np.int64), return_counts=True), strict=True))
        frames = frames_of.get(service, [])
        aps = scorer.frame_aps(results, [f.image_id for f in frames if n_truth.get(f.image_id)])
        scored[service, config] = [
            (aps.get(f.image_id, math.nan), int(counts.get(f.image_id, 0))) for f in frames
        ]
    rows = []
    for service, config, source in configs:
        for frame, (ap, n_det) in zip(
            frames_of.get(service, []), scored[service, source], strict=True
        ):
            rows.append(
                {
                    "service": service,
                    "config": config,
                    "image_id": frame.image_id,
                    "segment": frame.segment,
                    "timestamp": frame.timestamp,
                    "label": frame.label,
                    "width": frame.width,
                    "height": frame.height,
                    "accuracy": ap,
                    "n_truth": int(n_truth.get(frame.image_id, 0)),
                    "n_detections": n_det,
                    "evaluated_as": source,
                }
            )
    return pa.Table.from_pylist(rows, schema=PERFRAME_SCHEMA)


def detections_table(evaluated: Mapping[tuple[str, str], Detections]) -> pa.Table:
    parts = []
    for (service, config), dets in evaluated.items():
        cols: dict[str, Any] = {"service": [service] * len(dets), "config": [config] * len(dets)}
        for i, name in enumerate(DET_COLUMNS):
            cols[name] = (
                dets[:, i].astype(np.int64) if name in ("image_id", "category_id") else dets[:, i]
            )
        parts.append(pa.table(cols, schema=DETECTION_SCHEMA))
    return pa.concat_tables(parts) if parts else DETECTION_SCHEMA.empty_table()


def boxes_table(boxes: Boxes) -> pa.Table:
    x, y, w, h = boxes.xywh.T if len(boxes) else np.zeros((4, 0))
    return pa.table(
        {
            "image_id": boxes.image_id,
            "category_id": boxes.category_id,
            "x": x,
            "y": y,
            "w": w,
            "h": h,
            "iscrowd": boxes.iscrowd,
        },
        schema=BOX_SCHEMA,
    )


def write_shard(folder: Path, data: ShardData) -> None:
    """The three files of a shard into `folder` (the caller renames it into place)."""
    for name, table in zip(_FILES, (data.frames, data.detections, data.boxes), strict=True):
        write_parquet(folder / name, table, SHARD_KIND, data.meta)


SHARD_META: Shape = {
    "fingerprint": str,
    "dataset": {"dataset": str},
    "dataset_kind": str,
    "dataset_digest": str,
    "categories": [{"id": int, "name": str}],
    "shard_index": int,
    "shard_count": int,
    "skipped": {"count": int, "of_boxes": int, "reasons": Each(int)},
    "inherits": Each(str),
}
"""What the merge reads from a shard's metadata (docs/accuracy-format.md)."""


def shard_files(folder: str | Path) -> list[Path]:
    """The files of a shard folder (what `merge` reads, so no output may be one)."""
    return [Path(folder), *(Path(folder) / n for n in _FILES)]


def checked_table(
    path: str | Path, table: pa.Table, schema: pa.Schema, nullable: Sequence[str] = ()
) -> pa.Table:
    """`table` with exactly `schema`'s columns, cast, checked: no column missing or of
    another kind, no null (but in `nullable`), every float finite (NaN allowed where
    nullable: a frame without ground truth has no accuracy). EvalInputError names the
    first problem."""
    missing = [n for n in schema.names if n not in table.column_names]
    if missing:
        raise EvalInputError(f"{path}: missing columns {', '.join(missing)}")
    try:
        check_types(path, table, schema)
        table = table.select(schema.names).cast(schema)
    except FormatError as exc:
        raise EvalInputError(str(exc)) from None
    except (pa.ArrowException, ValueError) as exc:  # 1.5 as an id: truncation refused
        raise EvalInputError(f"{path}: a column of the wrong type ({exc})") from None
    if nulls := [c for c in schema.names if c not in nullable and table.column(c).null_count]:
        raise EvalInputError(f"{path}: missing values in {', '.join(nulls)}")
    for f in schema:
        if pa.types.is_floating(f.type):
            values = table.column(f.name).to_numpy(zero_copy_only=False).astype(np.float64)
            bad = ~np.isfinite(values)
            if f.name in nullable:
                bad &= ~np.isnan(values)
            if bad.any():
                raise EvalInputError(f"{path}: column {f.name} holds NaN or infinite values")
    return table


def _check_accuracies(path: str | Path, frames: pa.Table) -> None:
    """Per-frame accuracies are fractions (NaN or null: no ground truth on the frame)."""
    values = frames.column("accuracy").to_numpy(zero_copy_only=False).astype(np.float64)
    known = values[~np.isnan(values)]
    if ((known < 0) | (known > 1)).any():
        bad = known[(known < 0) | (known > 1)][0]
        raise EvalInputError(f"{path}: accuracy {bad:g} is not a fraction in [0, 1]")


def read_shard(folder: str | Path) -> ShardData:
    """A shard folder, every file checked as any input: the metadata the merge reads, and
    each table's columns, types, nulls and values (NaN detections would score as perfect)."""
    path = Path(folder)
    if not path.is_dir() or any(not (path / n).is_file() for n in _FILES):
        raise EvalInputError(f"{path}: not a turbo-eval shard folder ({', '.join(_FILES)})")
    meta = read_meta(path / _FILES[0], SHARD_KIND)
    try:
        check_shape(meta, SHARD_META, f"{path / _FILES[0]}: 'turbo' metadata")
        tables = [read_table(path / n) for n in _FILES]
    except FormatError as exc:
        raise EvalInputError(str(exc)) from None
    Shard(meta["shard_index"], meta["shard_count"])  # 0 <= index < count
    frames, detections, boxes = (
        checked_table(path / name, table, schema, nullable)
        for name, table, schema, nullable in zip(
            _FILES,
            tables,
            (PERFRAME_SCHEMA, DETECTION_SCHEMA, BOX_SCHEMA),
            (("accuracy",), (), ()),
            strict=True,
        )
    )
    _check_accuracies(path / _FILES[0], frames)
    return ShardData(meta, frames, detections, boxes)


_SAME = ("fingerprint", "dataset_digest", "shard_count", "categories", "dataset_kind")


def merge_shards(shards: Sequence[ShardData]) -> ShardData:
    """The shards of one run, checked to be complete and alike, as one."""
    if not shards:
        raise EvalInputError("no shards to merge")
    first = shards[0].meta
    for shard in shards[1:]:
        for key in _SAME:
            if shard.meta.get(key) != first.get(key):
                raise EvalInputError(f"shards differ in {key}: not shards of one run")
    indices = sorted(int(s.meta["shard_index"]) for s in shards)
    if indices != list(range(int(first["shard_count"]))):
        raise EvalInputError(
            f"shards {indices} are not the complete set 0..{int(first['shard_count']) - 1}"
        )
    skipped: dict[str, int] = {}
    for s in shards:
        for k, v in s.meta["skipped"]["reasons"].items():
            skipped[k] = skipped.get(k, 0) + v
    meta = {
        **{k: v for k, v in first.items() if k not in ("shard_index", "skipped")},
        "skipped": {
            "count": sum(skipped.values()),
            "of_boxes": sum(int(s.meta["skipped"]["of_boxes"]) for s in shards),
            "reasons": skipped,
        },
    }
    frames = pa.concat_tables([s.frames for s in shards])
    order = pa.compute.sort_indices(
        frames,
        [(c, "ascending") for c in ("service", "config", "segment", "timestamp", "image_id")],
    )
    return ShardData(
        meta,
        frames.take(order),
        pa.concat_tables([s.detections for s in shards]),
        pa.concat_tables([s.boxes for s in shards]),
    )


def _dataset_of(data: ShardData) -> Dataset:
    images = {
        r["image_id"]: r
        for r in data.frames.select(
            ["image_id", "service", "segment", "timestamp", "label", "width", "height"]
        ).to_pylist()
    }
    frames = tuple(
        FrameRef(
            r["image_id"],
            r["service"],
            r["segment"],
            r["timestamp"],
            r["label"],
            r["width"],
            r["height"],
            "",
        )
        for r in images.values()
    )
    b = data.boxes
    boxes = Boxes(
        b.column("image_id").to_numpy(),
        b.column("category_id").to_numpy(),
        np.stack([b.column(c).to_numpy() for c in "xywh"], axis=1).reshape(-1, 4),
        b.column("iscrowd").to_numpy(),
    )
    cats = tuple(Category(int(c["id"]), str(c["name"])) for c in data.meta["categories"])
    meta = data.meta
    return Dataset(
        meta["dataset_kind"],
        meta["dataset"]["dataset"],
        meta["dataset_digest"],
        cats,
        frames,
        boxes,
        Skipped(),
    )


def accuracy_rows(data: ShardData) -> tuple[AccuracyRow, ...]:
    """Dataset mAP per evaluated (service, configuration), re-scored from all detections.

    Inheriting lossless configurations get no row: the compiler gives them their
    representative's accuracy and records it as `inherited` (docs/bundle-format.md)."""
    dataset = _dataset_of(data)
    scorer = Scorer(dataset.coco_truth())
    inherits: Mapping[str, str] = data.meta["inherits"]
    heirs: dict[str, list[str]] = {}
    for heir, lead in inherits.items():
        heirs.setdefault(lead, []).append(heir.split("/", 1)[1])
    dets = data.detections
    rows = []
    frames = data.frames
    for key in sorted(
        {(r["service"], r["config"]) for r in frames.select(["service", "config"]).to_pylist()}
    ):
        service, config = key
        if f"{service}/{config}" in inherits:
            continue
        mask = pa.compute.and_(
            pa.compute.equal(dets.column("service"), service),
            pa.compute.equal(dets.column("config"), config),
        )
        mine = dets.filter(mask)
        array = np.stack(
            [mine.column(c).to_numpy().astype(np.float64) for c in DET_COLUMNS], axis=1
        )
        ids = sorted({f.image_id for f in dataset.frames if f.service == service})
        ap = scorer.dataset_ap(
            scorer.results(array.reshape(-1, len(DET_COLUMNS)), f"{service}/{config}"), ids
        )
        if math.isnan(ap):
            raise EvalInputError(
                f"{service}/{config}: the frames have no ground-truth box to score"
            )
        n_boxes = int(np.isin(dataset.boxes.image_id, ids).sum())
        note = (
            f"COCO mAP@[.5:.95] (pycocotools {library()['version']}) on {dataset.kind} "
            f"{dataset.digest[:12]}: {len(ids)} frames, {n_boxes} boxes"
        )
        if heirs.get(f"{service}/{config}"):
            note += f"; lossless {', '.join(sorted(heirs[f'{service}/{config}']))} inherit it"
        rows.append(AccuracyRow(service, config, ap, "measured", note))
    return tuple(rows)


def output_meta(data: ShardData) -> dict[str, Any]:
    """What both output files record: dataset, counts, metric, library, sharing."""
    n_frames = len(set(data.frames.column("image_id").to_pylist()))
    return {
        "dataset": {
            **data.meta["dataset"],
            "kind": data.meta["dataset_kind"],
            "digest": data.meta["dataset_digest"],
            "frames": n_frames,
            "boxes": data.boxes.num_rows,
            "skipped_boxes": data.meta["skipped"],
        },
        "categories": data.meta["categories"],
        "metric": METRIC,
        "frame_metric": FRAME_METRIC,
        "library": library(),
        "inherits": data.meta["inherits"],
        "shards": data.meta["shard_count"],
        "source": "measured",
    }


def write_outputs(data: ShardData, accuracy_path: str | Path, perframe_path: str | Path) -> None:
    """The accuracy table (`turbo-curves build --accuracy`) and the per-frame table. Both
    are computed before either is written, so a failure writes nothing."""
    rows = accuracy_rows(data)
    meta = output_meta(data)
    table = pa.Table.from_pylist([r.__dict__ for r in rows], schema=ACCURACY_SCHEMA)
    write_parquet(perframe_path, data.frames, PERFRAME_KIND, meta)
    write_parquet(
        accuracy_path, table, ACCURACY_TABLE_KIND, {**meta, "per_frame": str(perframe_path)}
    )


PERFRAME_META: Shape = {"dataset": Maybe(dict), "frame_metric": Maybe(OrNull(str))}
"""What `dynamic` and `windows` read from a per-frame table's metadata."""


def read_perframe(path: str | Path) -> tuple[pa.Table, dict[str, Any]]:
    """A per-frame accuracy table, checked as a shard's frames (docs/accuracy-format.md)."""
    meta = read_meta(path, PERFRAME_KIND)
    try:
        check_shape(meta, PERFRAME_META, f"{path}: 'turbo' metadata")
        table = read_table(path)
    except FormatError as exc:
        raise EvalInputError(str(exc)) from None
    table = checked_table(path, table, PERFRAME_SCHEMA, ("accuracy",))
    _check_accuracies(path, table)
    return table, meta
