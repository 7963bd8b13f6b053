"""The Waymo Open Dataset v2 reader, on camera_image and camera_box files the test writes."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from evaluator.datasets import Shard, iter_pixels, list_services, load_dataset
from evaluator.errors import EvalInputError

SEG = "key.segment_context_name"
TS = "key.frame_timestamp_micros"
CAM = "key.camera_name"
BOX = "[CameraBoxComponent]"


def _jpeg(width: int, height: int, value: int) -> bytes:
    ok, data = cv2.imencode(".jpg", np.full((height, width, 3), value, np.uint8))
    assert ok
    return data.tobytes()


def write_waymo(root: Path, boxes: list[tuple] | None = None) -> Path:
    """Two segments x two times x cameras 1 (front, 64x48) and 4 (side_left, 64x30)."""
    rows = [(seg, ts, cam) for seg in ("segB", "segA") for ts in (2_000, 1_000) for cam in (4, 1)]
    (root / "camera_image").mkdir(parents=True)
    (root / "camera_box").mkdir(parents=True)
    images = pa.table(
        {
            SEG: [r[0] for r in rows],
            TS: [r[1] for r in rows],
            CAM: [r[2] for r in rows],
            "[CameraImageComponent].image": [
                _jpeg(64, 48 if cam == 1 else 30, 10 * i) for i, (_, _, cam) in enumerate(rows)
            ],
        }
    )
    pq.write_table(images, root / "camera_image" / "part0.parquet", row_group_size=3)
    if boxes is None:
        boxes = [
            ("segA", 1_000, 1, 20.0, 10.0, 8.0, 6.0, 1),
            ("segB", 2_000, 4, 30.0, 15.0, 4.0, 10.0, 2),
        ]
    names = [
        SEG,
        TS,
        CAM,
        f"{BOX}.box.center.x",
        f"{BOX}.box.center.y",
        f"{BOX}.box.size.x",
        f"{BOX}.box.size.y",
        f"{BOX}.type",
    ]
    pq.write_table(
        pa.table({n: [b[i] for b in boxes] for i, n in enumerate(names)}),
        root / "camera_box" / "part0.parquet",
    )
    return root


def test_reader_orders_frames_and_converts_boxes(tmp_path: Path) -> None:
    root = write_waymo(tmp_path / "waymo")
    assert list_services(root) == ("front", "side_left")
    ds = load_dataset(root)
    assert ds.kind == "waymo-v2" and [c.name for c in ds.categories] == [
        "unknown",
        "vehicle",
        "pedestrian",
        "sign",
        "cyclist",
    ]
    assert [(f.segment, f.timestamp, f.service) for f in ds.frames[:3]] == [
        ("segA", 1000, "front"),
        ("segA", 1000, "side_left"),
        ("segA", 2000, "front"),
    ]
    sizes = {f.service: (f.width, f.height) for f in ds.frames}
    assert sizes == {"front": (64, 48), "side_left": (64, 30)}
    front = next(f for f in ds.frames if f.label == "segA/1000/front")
    i = list(ds.boxes.image_id).index(front.image_id)
    assert ds.boxes.xywh[i].tolist() == [16.0, 7.0, 8.0, 6.0] and ds.boxes.category_id[i] == 1
    pixels = dict((f.label, p) for f, p in iter_pixels(ds.frames))
    assert pixels["segA/1000/front"].shape == (48, 64, 3)


def test_shards_partition_the_frames(tmp_path: Path) -> None:
    root = write_waymo(tmp_path / "waymo")
    whole = {f.image_id for f in load_dataset(root).frames}
    parts = [{f.image_id for f in load_dataset(root, shard=Shard(i, 3)).frames} for i in range(3)]
    assert set().union(*parts) == whole and sum(map(len, parts)) == len(whole)
    assert len(load_dataset(root, max_frames=1).frames) == 2  # one per camera


@pytest.mark.parametrize(
    ("box", "message"),
    [
        (("segC", 1_000, 1, 20.0, 10.0, 8.0, 6.0, 1), "names no camera image"),
        (("segA", 1_000, 1, 20.0, 10.0, 8.0, 6.0, 9), "unknown box type"),
        (("segA", 1_000, 1, 20.0, 10.0, -8.0, 6.0, 1), "boxes are bad"),
    ],
)
def test_bad_waymo_labels(tmp_path: Path, box: tuple, message: str) -> None:
    root = write_waymo(tmp_path / "waymo", [box])
    with pytest.raises(EvalInputError, match=message):
        load_dataset(root)
