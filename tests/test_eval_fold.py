"""The default detector factory: each configuration's pipeline folded over labelled frames, on a
tiny EfficientDet-D0 (input 128/192, tests/data/tiny_catalog.toml) and tiny synthetic images.

These tests check plumbing only: with random weights the mAP is meaningless, and nothing here
asserts its value beyond it being a valid score.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch
from eval_fakes import simple_boxes, write_coco

import models.efficientdet.detector as detector_module
from curves import Bundle
from curves.cli import main as curves_main
from evaluator.cli import main
from evaluator.fold import fold_factory
from formats.tables import read_accuracy_table
from models import create_model, load_catalog

TINY = Path(__file__).resolve().parent / "data" / "tiny_catalog.toml"
REFERENCE = Path(__file__).resolve().parents[1] / "artifacts" / "reference"
D0 = "tf_efficientdet_d0"


@pytest.fixture
def seen(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[tuple[Any, np.ndarray]]]:
    """Every (detector, input image) the inference step hands the network, which is not run
    (no detections: the network's output does not matter here)."""
    calls: list[tuple[Any, np.ndarray]] = []

    def spy(detector: Any, images: Any) -> torch.Tensor:
        calls.append((detector, torch.as_tensor(images).cpu().numpy().copy()))
        return torch.zeros((1, 100, 6))

    monkeypatch.setattr(detector_module, "predict", spy)
    yield calls


def _dataset(tmp_path: Path, n: int = 3) -> Path:
    return write_coco(tmp_path / "coco", simple_boxes(n), size=(96, 72))


def _meta(path: Path) -> dict[str, Any]:
    meta: dict[str, Any] = json.loads(pq.read_schema(path).metadata[b"turbo"])
    return meta


def test_end_to_end_with_random_weights(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], one_torch_thread: None
) -> None:
    """The whole run on the default fold. Random weights: its mAP is meaningless, so only
    that it is a score, that every configuration got one and that the run says so."""
    out = tmp_path / "acc.parquet"
    catalog = tmp_path / "cat.toml"  # both models at input 128: the smallest quick network
    catalog.write_text(TINY.read_text().replace("input_size = 192", "input_size = 128"))
    args = ["--dataset", str(_dataset(tmp_path, 2)), "--catalog", str(catalog), "-o", str(out)]
    assert main(args) == 0
    err = capsys.readouterr().err
    assert "RANDOM WEIGHTS" in err and "meaningless" in err
    rows = {r.config: r for r in read_accuracy_table(out)}
    assert set(rows) == {
        "v0-vehicle",
        "c0-image-raw",
        "c0-input-raw",
        "c0-image-jpeg90",
        "c0-input-jpeg90",
    }
    assert all(0.0 <= r.accuracy <= 1.0 and r.source == "measured" for r in rows.values())
    meta = _meta(out)
    assert meta["dataset"]["random_weights"] == ["c0", "v0"]
    assert meta["dataset"]["factory"].startswith("pipelines fold")
    frames = pq.read_table(tmp_path / "acc.frames.parquet")
    assert frames.num_rows == 7 * 2  # png rows inherit their raw sibling's


def test_lossless_configurations_feed_identical_pixels_and_jpeg_differs(
    tmp_path: Path, seen: list[tuple[Any, np.ndarray]]
) -> None:
    """Through the evaluator's own detectors: the model input of raw and PNG, image or input
    placement, is the same array; JPEG's decoded pixels are not."""
    catalog = load_catalog(str(TINY))
    factory = fold_factory(catalog, {}, categories=2)
    service = catalog.services["front"]
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (72, 96, 3), dtype=np.uint8)
    inputs = {}
    for config in service.configurations:
        if config.model == "c0":
            seen.clear()
            factory(service, config)(frame)
            (_, inputs[config.id]), *_ = seen
    raw = inputs["c0-image-raw"]
    assert raw.shape == (192, 192, 3)
    for lossless in ("c0-image-png", "c0-input-raw", "c0-input-png"):
        assert np.array_equal(inputs[lossless], raw), lossless
    for lossy in ("c0-image-jpeg90", "c0-input-jpeg90"):
        assert inputs[lossy].shape == raw.shape and not np.array_equal(inputs[lossy], raw)


def test_cli_run_feeds_jpeg_configurations_their_decoded_pixels(
    tmp_path: Path, seen: list[tuple[Any, np.ndarray]]
) -> None:
    out = tmp_path / "acc.parquet"
    ann = _dataset(tmp_path, 2)
    args = ["--dataset", str(ann), "--catalog", str(TINY), "--configs", "c0-image-*"]
    assert main([*args, "-o", str(out)]) == 0
    # Per frame: c0-image-jpeg90 then c0-image-raw (png inherits raw, so it is not run).
    assert len(seen) == 4
    for i in (0, 2):
        assert not np.array_equal(seen[i][1], seen[i + 1][1])


def _save(tmp_path: Path, name: str, num_classes: int, lightning: bool = False) -> Path:
    bench = create_model(D0, input_size=128, num_classes=num_classes).bench
    state = {k: v.detach().clone() for k, v in bench.model.state_dict().items()}
    path = tmp_path / name
    if lightning:
        doc: dict[str, Any] = {
            "state_dict": {f"model.model.{k}": v for k, v in state.items()},
            "hyper_parameters": {"base_model": D0, "num_classes": num_classes},
        }
        torch.save(doc, path)
    else:
        torch.save(state, path)
    return path


def test_checkpoint_with_another_class_count_is_refused_before_any_frame(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], seen: list[tuple[Any, np.ndarray]]
) -> None:
    weights = _save(tmp_path, "five.pth", 5)
    out = tmp_path / "acc.parquet"
    args = ["--dataset", str(_dataset(tmp_path)), "--catalog", str(TINY), "-o", str(out)]
    assert main([*args, "--configs", "v0-*", "--checkpoint", f"v0={weights}"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "model v0" in err and "5 classes, the dataset 2" in err
    assert not seen and not out.exists() and not (tmp_path / "acc.parquet.work").exists()


def test_catalog_num_classes_other_than_the_dataset_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    catalog = tmp_path / "cat.toml"
    catalog.write_text(
        TINY.read_text().replace("input_size = 128\n", "input_size = 128\nnum_classes = 5\n")
    )
    out = tmp_path / "acc.parquet"
    args = ["--dataset", str(_dataset(tmp_path)), "--catalog", str(catalog), "-o", str(out)]
    assert main([*args, "--configs", "v0-*"]) == 2
    assert "catalog" in capsys.readouterr().err and not out.exists()


def test_checkpoint_unknown_model_or_with_a_factory_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    weights = _save(tmp_path, "two.pth", 2)
    args = ["--dataset", str(_dataset(tmp_path)), "--catalog", str(TINY), "-o", "x.parquet"]
    assert main([*args, "--checkpoint", f"nope={weights}"]) == 2
    assert "no model 'nope'" in capsys.readouterr().err
    assert main([*args, "--checkpoint", f"v0={weights}", "--factory", "eval_fakes:factory"]) == 2
    assert "not --factory" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("device", "message"), [("tpu7", "--device 'tpu7'"), ("meta", "use cpu or cuda")]
)
def test_unusable_device_is_refused_before_any_frame(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], device: str, message: str
) -> None:
    out = tmp_path / "acc.parquet"
    args = ["--dataset", str(_dataset(tmp_path)), "--catalog", str(TINY), "-o", str(out)]
    assert main([*args, "--device", device]) == 2
    assert message in capsys.readouterr().err and not out.exists()


def test_lightning_checkpoint_loads_with_the_authors_normalisation(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], seen: list[tuple[Any, np.ndarray]]
) -> None:
    """The authors' 5-class `.ckpt` on a 5-category dataset, through the profiler's loader:
    the model divides by the mean (their training code's rule), and no random-weight
    warning for the model it covers."""
    ann = _dataset(tmp_path)
    doc = json.loads(ann.read_text())
    doc["categories"] += [{"id": i, "name": f"c{i}"} for i in (3, 4, 5)]
    ann.write_text(json.dumps(doc))
    weights = _save(tmp_path, "waymo.ckpt", 5, lightning=True)
    out = tmp_path / "acc.parquet"
    args = ["--dataset", str(ann), "--catalog", str(TINY), "--configs", "v0-*"]
    assert main([*args, "--checkpoint", f"v0={weights}", "-o", str(out)]) == 0
    assert "RANDOM" not in capsys.readouterr().err
    assert {d.config.normalization for d, _ in seen} == {"mean-as-std"}
    assert {d.config.num_classes for d, _ in seen} == {5}
    meta = _meta(out)["dataset"]
    assert meta["random_weights"] == [] and meta["checkpoints"] == {"v0": str(weights)}
    assert "checkpoint:v0" in meta["inputs"]


def test_show_and_plot_say_what_the_accuracies_were_measured_on(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The build copies a measured table's data (kind, digest, frames) into the manifest;
    `show` prints it and `plot` puts it under the title (`accuracy_provenance`)."""
    ann = write_coco(tmp_path / "coco", simple_boxes())
    out = tmp_path / "acc.parquet"
    args = ["--dataset", str(ann), "--factory", "eval_fakes:factory", "--configs", "ed[12]-*"]
    assert main([*args, "-o", str(out)]) == 0
    digest = _meta(out)["dataset"]["digest"]
    bundle = tmp_path / "b.curves.zip"
    table = str(REFERENCE / "turbo-authors-configs.parquet")
    build = ["build", "--config-table", table, "--accuracy", str(out), "-o", str(bundle)]
    assert curves_main(build) == 0
    provenance = Bundle.load(bundle).manifest["accuracy_provenance"]
    assert provenance["source"] == "measured"
    assert provenance["dataset"] == {
        "kind": "coco",
        "digest": digest,
        "frames": 4,
        "boxes": 8,
        "random_weights": [],
    }
    capsys.readouterr()
    assert curves_main(["show", str(bundle), "--rtt", "20"]) == 0
    shown = capsys.readouterr().out
    assert f"Measured on coco {digest[:12]}: 4 frames, 8 boxes." in shown
    assert "measured" in shown.splitlines()[1]
    assert f"coco {digest[:12]}" in Bundle.load(bundle).accuracy_provenance()


def test_a_bundle_from_a_csv_accuracy_table_claims_no_measurement(
    reference_bundle: Bundle,
) -> None:
    assert "accuracy_provenance" not in reference_bundle.manifest
    assert "Measured on" not in reference_bundle.accuracy_provenance()
