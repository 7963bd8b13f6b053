"""Bad input: one line on stderr, exit 2, nothing written; a few bad boxes: a warning."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from eval_fakes import results_json, simple_boxes, truth_results, write_coco

from evaluator.cli import main


def _edit(ann: Path, change) -> None:  # type: ignore[no-untyped-def]
    doc = json.loads(ann.read_text())
    change(doc)
    ann.write_text(json.dumps(doc))


def _refused(tmp_path: Path, ann: Path, capsys: pytest.CaptureFixture[str], *extra: str) -> str:
    out = tmp_path / "out" / "acc.parquet"
    dets = results_json(tmp_path / "dets.json", truth_results(ann))
    args = ["--dataset", str(ann), "-o", str(out), *extra]
    if "--factory" not in extra:
        args += ["--detections", f"ed4-input-jpeg90={dets}"]
    assert main(args) == 2
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("turbo-eval: error: ")
    return err


def test_missing_image(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ann = write_coco(tmp_path / "coco", simple_boxes())
    (tmp_path / "coco" / "2.png").unlink()
    assert "images missing" in _refused(tmp_path, ann, capsys)


def test_annotation_naming_unknown_image(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    ann = write_coco(tmp_path / "coco", simple_boxes())
    _edit(ann, lambda d: d["annotations"][0].update(image_id=77))
    assert "name no image" in _refused(tmp_path, ann, capsys)


def test_unknown_category(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ann = write_coco(tmp_path / "coco", simple_boxes())
    _edit(ann, lambda d: d["annotations"][0].update(category_id=9))
    assert "unknown category" in _refused(tmp_path, ann, capsys)


@pytest.mark.parametrize(
    ("bbox", "why"), [([5, 5, -3, 4], "size not positive"), ([5, 5, 0, 4], "size not positive")]
)
def test_bad_boxes_beyond_a_few(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], bbox: list[float], why: str
) -> None:
    ann = write_coco(tmp_path / "coco", simple_boxes())
    _edit(ann, lambda d: d["annotations"][0].update(bbox=bbox))
    err = _refused(tmp_path, ann, capsys)
    assert "1 of 8 boxes are bad" in err and why in err


def test_class_count_mismatch(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ann = write_coco(tmp_path / "coco", simple_boxes())
    err = _refused(
        tmp_path, ann, capsys, "--factory", "eval_fakes:five_class_factory", "--configs", "ed1-*"
    )
    assert "the model has 5 classes, the dataset 2" in err


def test_image_size_not_the_json_one(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ann = write_coco(tmp_path / "coco", simple_boxes())
    _edit(ann, lambda d: d["images"][0].update(width=80))
    assert "the JSON says 80x48" in _refused(tmp_path, ann, capsys)


def test_a_few_bad_boxes_are_skipped_with_a_warning(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    boxes = {
        i: [(1 + k % 2, [1.0 + k, 1.0 + (i % 5), 3.0, 3.0]) for k in range(0, 50, 5)]
        for i in range(1, 11)
    }
    ann = write_coco(tmp_path / "coco", boxes, size=(64, 48))
    _edit(ann, lambda d: d["annotations"][0].update(bbox=[60, 40, -3, 30]))
    dets = results_json(tmp_path / "dets.json", truth_results(ann))
    out = tmp_path / "acc.parquet"
    assert main(["--dataset", str(ann), "--detections", f"c={dets}", "-o", str(out)]) == 0
    err = capsys.readouterr().err
    assert "warning: skipped 1 of 100 boxes (1 size not positive)" in err
    meta = json.loads(pq.read_schema(out).metadata[b"turbo"])
    assert meta["dataset"]["skipped_boxes"] == {
        "count": 1,
        "of_boxes": 100,
        "reasons": {"size not positive": 1},
    }
    assert meta["dataset"]["boxes"] == 99
