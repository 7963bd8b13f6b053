"""COCO mAP through pycocotools (no hand-written AP), over a dataset and per frame.

Detections are (N, 7) float64 arrays `[image_id, x, y, w, h, score, category_id]` in original
image pixels: the COCO results format, column-wise.
"""

from __future__ import annotations

import contextlib
import copy
import io
import math
from collections.abc import Iterator, Mapping, Sequence
from importlib import metadata
from typing import Any

import numpy as np
import numpy.typing as npt
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

from evaluator.datasets import numbers, whole_numbers
from evaluator.errors import EvalInputError

Detections = npt.NDArray[np.float64]
DET_COLUMNS = ("image_id", "x", "y", "w", "h", "score", "category_id")

METRIC = (
    "COCO mAP@[.5:.95]: mean over IoU thresholds 0.50:0.05:0.95 and categories of the "
    "101-point interpolated precision, bbox, area all, at most 100 detections per image "
    "(pycocotools COCOeval, iouType bbox, default parameters: stats[0])"
)
FRAME_METRIC = (
    "the same COCOeval with params.imgIds = [that frame] alone (categories without a ground-"
    "truth box on the frame do not count); NaN when the frame has no ground-truth box"
)


def library() -> dict[str, str]:
    return {"name": "pycocotools", "version": metadata.version("pycocotools")}


def empty_detections() -> Detections:
    return np.zeros((0, len(DET_COLUMNS)), np.float64)


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """pycocotools prints progress on stdout; the CLI's stdout carries results."""
    with contextlib.redirect_stdout(io.StringIO()):
        yield


def _coco(dataset: Mapping[str, Any]) -> COCO:
    coco = COCO()
    coco.dataset = dict(dataset)
    with _quiet():
        coco.createIndex()
    return coco


class Scorer:
    """The ground truth indexed once; detections of each configuration scored against it."""

    def __init__(self, truth: Mapping[str, Any]) -> None:
        self.truth = _coco(truth)
        self._image_ids = set(self.truth.getImgIds())
        self._category_ids = set(self.truth.getCatIds())

    def results(self, dets: Detections, origin: str) -> COCO:
        """Detections as a pycocotools results object (what `loadRes` builds, without its
        printing and without failing on an empty set)."""
        unknown_img = set(dets[:, 0].astype(np.int64).tolist()) - self._image_ids
        if unknown_img:
            raise EvalInputError(
                f"{origin}: detections name image ids not in the dataset, e.g. {min(unknown_img)}"
            )
        unknown_cat = set(dets[:, 6].astype(np.int64).tolist()) - self._category_ids
        if unknown_cat:
            raise EvalInputError(
                f"{origin}: detections name unknown categories {sorted(unknown_cat)}"
            )
        anns = [
            {
                "id": i + 1,
                "image_id": int(d[0]),
                "bbox": [float(d[1]), float(d[2]), float(d[3]), float(d[4])],
                "area": float(d[3] * d[4]),
                "score": float(d[5]),
                "category_id": int(d[6]),
                "iscrowd": 0,
            }
            for i, d in enumerate(dets)
        ]
        return _coco(
            {
                "images": self.truth.dataset["images"],
                "categories": self.truth.dataset["categories"],
                "annotations": anns,
            }
        )

    def _ap(self, results: COCO, image_ids: Sequence[int]) -> float:
        evaluator = COCOeval(self.truth, results, iouType="bbox")
        evaluator.params.imgIds = list(image_ids)
        with _quiet():
            evaluator.evaluate()
            evaluator.accumulate()
            evaluator.summarize()
        ap = float(evaluator.stats[0])
        return math.nan if ap < 0 else ap

    def dataset_ap(self, results: COCO, image_ids: Sequence[int]) -> float:
        """mAP over the given frames together (NaN without any ground-truth box)."""
        return self._ap(results, image_ids)

    def frame_aps(self, results: COCO, image_ids: Sequence[int]) -> dict[int, float]:
        """mAP of each frame alone (`FRAME_METRIC`), from one `evaluate` over all of them.

        stats[0] reads only area "all" at 100 detections, and COCOeval computes each (image,
        category, area range) match independently, so the per-frame run evaluates just that
        range and limit, cuts each frame's matches (`evalImgs`, ordered category, area range,
        image) out, `accumulate`s them alone and averages the precision entries that exist,
        as `summarize` does for stats[0]: the numbers of a default COCOeval on that frame
        alone (a test checks them against such runs), at a fraction of the cost.
        """
        if not image_ids:
            return {}
        full = COCOeval(self.truth, results, iouType="bbox")
        full.params.imgIds = list(image_ids)
        full.params.areaRng, full.params.areaRngLbl = [[0, 1e10]], ["all"]
        full.params.maxDets = [100]
        with _quiet():
            full.evaluate()
        ids = list(full.params.imgIds)  # evaluate sorts them
        out = {}
        for i, image_id in enumerate(ids):
            one = copy.copy(full)
            one.params = copy.copy(full._paramsEval)
            one.params.imgIds = [image_id]
            one._paramsEval = copy.copy(one.params)
            one.evalImgs = [full.evalImgs[k * len(ids) + i] for k in range(len(full.params.catIds))]
            with _quiet():
                one.accumulate()
            precision = one.eval["precision"]
            valid = precision[precision > -1]
            out[int(image_id)] = float(valid.mean()) if valid.size else math.nan
        return out


def from_boxes(
    image_id: int, boxes: npt.ArrayLike, category_ids: Sequence[int], origin: str
) -> Detections:
    """A detector's (K, 6) `[x1, y1, x2, y2, score, class]` rows (class k: the dataset's k-th
    category) as detections of one image."""
    rows = np.asarray(boxes, np.float64).reshape(-1, 6) if np.size(boxes) else np.zeros((0, 6))
    if not np.isfinite(rows).all():
        raise EvalInputError(f"{origin}: detections hold NaN or infinite values")
    classes = rows[:, 5].astype(np.int64)
    if ((classes < 0) | (classes >= len(category_ids))).any() or (classes != rows[:, 5]).any():
        raise EvalInputError(
            f"{origin}: class ids must be integers in 0..{len(category_ids) - 1}, got "
            f"{sorted(set(rows[:, 5].tolist()))[:5]}"
        )
    out = np.empty((len(rows), 7), np.float64)
    out[:, 0] = image_id
    out[:, 1:3] = rows[:, 0:2]
    out[:, 3:5] = rows[:, 2:4] - rows[:, 0:2]
    out[:, 5] = rows[:, 4]
    out[:, 6] = np.asarray(category_ids, np.int64)[classes]
    return out


def read_results_json(path: str, data: Any) -> Detections:
    """A COCO results JSON (a list of {image_id, category_id, bbox, score}) as detections."""
    if not isinstance(data, list) or any(type(d) is not dict for d in data):
        raise EvalInputError(f"{path}: a COCO results file is a JSON list of detections")
    try:
        for d in data:
            box = d["bbox"]
            if type(box) is not list or len(box) != 4 or not numbers(*box, d["score"]):
                raise EvalInputError(
                    f"{path}: detection {d!r} needs bbox [x, y, width, height] and a score, numbers"
                )
        ids = [whole_numbers([d[k] for d in data], k, path) for k in ("image_id", "category_id")]
        rows = [[0, *d["bbox"], d["score"], 0] for d in data]
        dets = np.array(rows, np.float64).reshape(-1, len(DET_COLUMNS))
    except (KeyError, TypeError, ValueError) as exc:
        raise EvalInputError(f"{path}: malformed detection ({exc!r})") from None
    dets[:, 0], dets[:, 6] = ids
    if not np.isfinite(dets).all():
        raise EvalInputError(f"{path}: detections hold NaN or infinite values")
    return dets
