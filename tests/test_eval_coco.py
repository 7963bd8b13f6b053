"""Scoring on a synthetic COCO set: ground truth scores 1, shifted boxes what pycocotools
gives, lossless configurations share one evaluation, and the output is what the compiler reads."""

from __future__ import annotations

import contextlib
import io
import json
import math
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from eval_fakes import CALLS, results_json, simple_boxes, truth_results, write_coco
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

from curves import Bundle
from curves.cli import main as curves_main
from curves.compile import Settings, compile_rows
from evaluator.cli import main
from formats.tables import read_accuracy_table, read_config_table

REFERENCE = Path(__file__).resolve().parents[1] / "artifacts" / "reference"


def _oracle(annotations: Path, dets: list[dict], image_ids: list[int]) -> float:
    """COCO mAP computed directly with pycocotools, as a user would."""
    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO(str(annotations))
        e = COCOeval(gt, gt.loadRes(dets), "bbox")
        e.params.imgIds = image_ids
        e.evaluate()
        e.accumulate()
        e.summarize()
    return float(e.stats[0])


def _run(tmp_path: Path, annotations: Path, dets: list[dict]) -> tuple[list, list[dict]]:
    det_file = results_json(tmp_path / "dets.json", dets)
    out = tmp_path / "acc.parquet"
    code = main(
        [
            "--dataset",
            str(annotations),
            "--detections",
            f"ed4-input-jpeg90={det_file}",
            "-o",
            str(out),
        ]
    )
    assert code == 0
    return list(read_accuracy_table(out)), pq.read_table(
        tmp_path / "acc.frames.parquet"
    ).to_pylist()


def test_ground_truth_detections_score_one(tmp_path: Path) -> None:
    ann = write_coco(tmp_path / "coco", simple_boxes())
    rows, frames = _run(tmp_path, ann, truth_results(ann))
    assert [(r.service, r.config, r.accuracy, r.source) for r in rows] == [
        ("front", "ed4-input-jpeg90", 1.0, "measured")
    ]
    assert [f["accuracy"] for f in frames] == pytest.approx([1.0] * 4, abs=1e-12)
    assert {f["n_truth"] for f in frames} == {2}


@pytest.mark.parametrize("dx", [1.0, 3.0, 6.0])
def test_shifted_boxes_score_what_pycocotools_gives(tmp_path: Path, dx: float) -> None:
    ann = write_coco(tmp_path / "coco", simple_boxes())
    dets = truth_results(ann, dx)
    rows, frames = _run(tmp_path, ann, dets)
    assert rows[0].accuracy == pytest.approx(_oracle(ann, dets, [1, 2, 3, 4]), abs=1e-12)
    for f in frames:
        assert f["accuracy"] == pytest.approx(_oracle(ann, dets, [f["image_id"]]), abs=1e-12)
    assert rows[0].accuracy < 1.0


def test_frame_without_ground_truth_is_nan_and_metadata_records_the_metric(tmp_path: Path) -> None:
    boxes = simple_boxes(3) | {4: []}
    ann = write_coco(tmp_path / "coco", boxes)
    _, frames = _run(tmp_path, ann, truth_results(ann))
    by_id = {f["image_id"]: f for f in frames}
    assert math.isnan(by_id[4]["accuracy"]) and by_id[4]["n_truth"] == 0
    meta = json.loads(pq.read_schema(tmp_path / "acc.parquet").metadata[b"turbo"])
    assert meta["kind"] == "accuracy-table" and meta["source"] == "measured"
    assert meta["library"]["name"] == "pycocotools" and meta["library"]["version"] == "2.0.11"
    assert "mAP@[.5:.95]" in meta["metric"] and "imgIds" in meta["frame_metric"]
    assert meta["dataset"]["frames"] == 4 and meta["dataset"]["boxes"] == 6
    assert len(meta["dataset"]["digest"]) == 64


def test_factory_run_shares_lossless_pixels_and_feeds_the_compiler(tmp_path: Path) -> None:
    ann = write_coco(tmp_path / "coco", simple_boxes())
    out = tmp_path / "acc.parquet"
    CALLS.clear()
    args = ["--dataset", str(ann), "--factory", "eval_fakes:factory", "--configs", "ed[12]-*"]
    assert main([*args, "-o", str(out)]) == 0
    # Lossless ed2-image-raw/png share one run, as do ed2-input-raw/png; JPEG runs alone.
    jpeg = {f"ed2-{p}-jpeg{q}" for p in ("image", "input") for q in (95, 90, 75, 50)}
    assert set(CALLS) == {"ed1-vehicle", "ed2-image-raw", "ed2-input-raw"} | jpeg
    assert all(n == 4 for n in CALLS.values())
    rows = {r.config: r for r in read_accuracy_table(out)}
    assert "ed2-image-png" not in rows
    assert rows["ed1-vehicle"].accuracy == pytest.approx(1.0)
    assert "ed2-image-png inherit" in rows["ed2-image-raw"].note
    frames = pq.read_table(tmp_path / "acc.frames.parquet").to_pylist()
    png = [f for f in frames if f["config"] == "ed2-image-png"]
    assert len(png) == 4 and {f["evaluated_as"] for f in png} == {"ed2-image-raw"}
    # The compiler takes the table: lossless rows without their own inherit the measured one.
    config_rows = [
        r
        for r in read_config_table(REFERENCE / "turbo-authors-configs.parquet").rows
        if r.model in ("ed1", "ed2")
    ]
    compiled = compile_rows(config_rows, tuple(rows.values()), Settings())
    sources = {c.row.config: c.accuracy_source for c in compiled.resolution.configurations}
    assert sources["ed1-vehicle"] == "measured" and sources["ed2-image-raw"] == "measured"
    assert sources["ed2-image-png"] == "inherited"
    table = str(REFERENCE / "turbo-authors-configs.parquet")
    bundle = tmp_path / "b.curves.zip"
    assert (
        curves_main(["build", "--config-table", table, "--accuracy", str(out), "-o", str(bundle)])
        == 0
    )
    assert "measured" in Bundle.load(bundle).accuracy_provenance()


def test_detections_with_unknown_image_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ann = write_coco(tmp_path / "coco", simple_boxes())
    dets = [
        *truth_results(ann),
        {"image_id": 99, "category_id": 1, "bbox": [0, 0, 1, 1], "score": 1},
    ]
    det_file = results_json(tmp_path / "dets.json", dets)
    code = main(
        ["--dataset", str(ann), "--detections", f"x={det_file}", "-o", str(tmp_path / "a.parquet")]
    )
    assert code == 2
    assert not (tmp_path / "a.parquet").exists() and not (tmp_path / "a.parquet.work").exists()
    assert "image ids not in the dataset" in capsys.readouterr().err


def test_numpy_free_of_nan_rows(tmp_path: Path) -> None:
    """Shifting detections off the image entirely scores 0 everywhere, not NaN."""
    ann = write_coco(tmp_path / "coco", simple_boxes())
    rows, frames = _run(tmp_path, ann, truth_results(ann, 40.0))
    assert rows[0].accuracy == 0.0
    assert np.array([f["accuracy"] for f in frames]).tolist() == [0.0] * 4


def test_per_frame_ap_with_a_category_absent_from_the_frame(tmp_path: Path) -> None:
    """A false positive of a category the frame lacks: per-frame AP as COCOeval on the frame."""
    boxes = simple_boxes(3) | {4: [(1, [5.0, 5.0, 20.0, 12.0])]}
    ann = write_coco(tmp_path / "coco", boxes)
    extra = {"image_id": 4, "category_id": 2, "bbox": [30.0, 20.0, 10.0, 16.0], "score": 0.99}
    dets = [*truth_results(ann, 2.0), extra]
    _, frames = _run(tmp_path, ann, dets)
    for f in frames:
        assert f["accuracy"] == pytest.approx(_oracle(ann, dets, [f["image_id"]]), abs=1e-12)


def test_boxes_outside_the_image_are_scored_as_pycocotools_scores_them(tmp_path: Path) -> None:
    """Annotations are scored as they are: boxes reaching past the border (and one wholly
    outside) stay ground truth, so turbo-eval's mAP is pycocotools' on the same file."""
    boxes = simple_boxes()
    boxes[1] = [*boxes[1], (1, [-6.0, 2.0, 14.0, 10.0]), (2, [70.0, 30.0, 20.0, 30.0])]
    boxes[2] = [*boxes[2], (1, [100.0, 100.0, 8.0, 8.0])]  # wholly outside a 80x48 image
    ann = write_coco(tmp_path / "coco", boxes)
    dets = truth_results(ann, 2.0)
    dets = [d for d in dets if d["bbox"][0] >= 0 and d["bbox"][0] < 70]  # some missed
    rows, frames = _run(tmp_path, ann, dets)
    assert rows[0].accuracy == _oracle(ann, dets, [1, 2, 3, 4])
    for f in frames:
        assert f["accuracy"] == pytest.approx(_oracle(ann, dets, [f["image_id"]]), abs=1e-12)
    assert {f["image_id"]: f["n_truth"] for f in frames}[1] == len(boxes[1])
