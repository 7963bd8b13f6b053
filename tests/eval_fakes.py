"""Synthetic labelled data and a fake detector for the evaluator tests and benchmark.

Images are black with one solid rectangle per object: red for category 1, green for
category 2. The fake detector finds them again from the pixels, so what it reports depends
on what the configuration's data path delivers.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from models.catalog import Configuration, Service

COLOURS = {1: (255, 0, 0), 2: (0, 255, 0)}  # RGB per category id
CATEGORIES = [{"id": 1, "name": "vehicle"}, {"id": 2, "name": "pedestrian"}]
CALLS: Counter[str] = Counter()
"""Frames each fake detector ran on, by configuration id (the lossless-sharing test reads it)."""


def write_coco(
    folder: Path,
    boxes: dict[int, list[tuple[int, list[float]]]],
    size: tuple[int, int] = (64, 48),
    segments: dict[int, str] | None = None,
) -> Path:
    """Images 1..n (PNG) with the given (category, [x, y, w, h]) boxes, and their JSON."""
    folder.mkdir(parents=True, exist_ok=True)
    width, height = size
    images, anns = [], []
    for image_id, objects in boxes.items():
        rgb = np.zeros((height, width, 3), np.uint8)
        for cat, (x, y, w, h) in objects:
            rgb[int(y) : int(y + h), int(x) : int(x + w)] = COLOURS.get(cat, (0, 0, 255))
            anns.append(
                {
                    "id": len(anns) + 1,
                    "image_id": image_id,
                    "category_id": cat,
                    "bbox": [x, y, w, h],
                    "area": w * h,
                    "iscrowd": 0,
                }
            )
        cv2.imwrite(str(folder / f"{image_id}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        image: dict[str, Any] = {
            "id": image_id,
            "file_name": f"{image_id}.png",
            "width": width,
            "height": height,
        }
        if segments:
            image |= {"segment": segments[image_id], "timestamp": image_id}
        images.append(image)
    path = folder / "annotations.json"
    path.write_text(json.dumps({"images": images, "annotations": anns, "categories": CATEGORIES}))
    return path


def simple_boxes(n_images: int = 4) -> dict[int, list[tuple[int, list[float]]]]:
    """One red and one green rectangle per image, at places that move with the image id."""
    return {
        i: [(1, [2.0 + i, 3.0, 20.0, 12.0]), (2, [30.0, 20.0 + i, 10.0, 16.0])]
        for i in range(1, n_images + 1)
    }


class FakeDetector:
    """Finds the solid rectangles of each category colour: (K, 6) in original pixels."""

    def __init__(self, config: str, num_classes: int = 2) -> None:
        self.config = config
        self.num_classes = num_classes

    def __call__(self, frame: np.ndarray) -> np.ndarray:
        CALLS[self.config] += 1
        rows = []
        for k, (r, g, b) in enumerate(COLOURS.values()):
            mask = (
                (np.abs(frame[..., 0].astype(int) - r) < 64)
                & (np.abs(frame[..., 1].astype(int) - g) < 64)
                & (np.abs(frame[..., 2].astype(int) - b) < 64)
            )
            n, _, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8))
            for x, y, w, h, _area in stats[1:n]:
                rows.append([x, y, x + w, y + h, 0.9, k])
        return np.array(rows, np.float64).reshape(-1, 6)


def factory(service: Service, config: Configuration) -> FakeDetector:
    return FakeDetector(config.id)


def five_class_factory(service: Service, config: Configuration) -> FakeDetector:
    """A model with the TURBO authors' 5 classes, for a 2-category dataset: refused."""
    return FakeDetector(config.id, num_classes=5)


def results_json(path: Path, dets: list[dict[str, Any]]) -> Path:
    path.write_text(json.dumps(dets))
    return path


def truth_results(annotations: Path, dx: float = 0.0) -> list[dict[str, Any]]:
    """The ground truth of a COCO file as detections, shifted right by dx pixels."""
    doc = json.loads(annotations.read_text())
    return [
        {
            "image_id": a["image_id"],
            "category_id": a["category_id"],
            "bbox": [a["bbox"][0] + dx, *a["bbox"][1:]],
            "score": 0.5 + 0.01 * a["id"],
        }
        for a in doc["annotations"]
    ]
