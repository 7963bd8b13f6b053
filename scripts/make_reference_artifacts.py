"""Regenerate artifacts/reference/ from shared/reference/ (see artifacts/reference/README.md).

.venv/bin/python scripts/make_reference_artifacts.py [--shared DIR] [--out DIR]
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
import tomllib
from pathlib import Path

from curves.tables import (
    AccuracyRow,
    ConfigRow,
    ConfigTable,
    import_turbo_csv,
    write_accuracy_csv,
    write_config_table,
)
from profiler.storage import file_sha256

ROOT = Path(__file__).resolve().parents[1]
CATALOG = ROOT / "models" / "default_catalog.toml"

JPEG_PENALTY = {95: 0.005, 90: 0.010, 75: 0.020, 50: 0.040}
"""ASSUMPTION, not measured: mAP lost to JPEG at each quality, subtracted from the model's
COCO mAP for both placements. Replace with measured accuracies when there are any."""

COCO_NOTE = (
    "COCO val2017 mAP of the ported TF EfficientDet weights (effdet README): a stand-in, "
    "not the paper's Waymo accuracy"
)
AUTHORS_CSV = "turbo-authors-experiment-model-info.csv"
MOTION_SERVICE = "motion"
MOTION_CONFIGS = {"MotionCNN": "motioncnn-vehicle", "MotionTransformer": "mtr-tracks-raw"}


def detection_models() -> tuple[list[str], list[str], list[str], dict[str, str]]:
    """Camera services, vehicle and cloud models, and each model's architecture: the catalog."""
    catalog = tomllib.loads(CATALOG.read_text(encoding="utf-8"))
    task = catalog["tasks"]["detection"]
    cameras = [s for s, e in catalog["services"].items() if e["task"] == "detection"]
    arch = {k: v["architecture"] for k, v in catalog["models"].items()}
    return cameras, task["vehicle"], task["cloud"], arch


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def accuracy_rows(shared: Path) -> list[AccuracyRow]:
    coco = {
        r["effdet_name"]: float(r["coco_val2017_map"])
        for r in read_csv(shared / "efficientdet-coco-val2017-map.csv")
    }
    cameras, vehicle, cloud, arch = detection_models()
    rows = []
    for service in cameras:
        rows += [
            AccuracyRow(service, m, coco[arch[m]], "published", COCO_NOTE) for m in vehicle + cloud
        ]
        rows += [
            AccuracyRow(
                service,
                f"{m}-{placement}-jpeg{q}",
                round(coco[arch[m]] - penalty, 6),
                "assumed",
                f"ASSUMPTION: {m}'s COCO stand-in mAP {coco[arch[m]]} minus {penalty} for JPEG "
                f"q{q} (scripts/make_reference_artifacts.py JPEG_PENALTY)",
            )
            for m in cloud
            for placement in ("image", "input")
            for q, penalty in JPEG_PENALTY.items()
        ]
    for r in read_csv(shared / "motion-models.csv"):
        note = f"mAP on WOMD validation; {r['source']}"
        rows.append(
            AccuracyRow(
                MOTION_SERVICE,
                MOTION_CONFIGS[r["model"]],
                float(r["map_womd_val"]),
                "published",
                note,
            )
        )
    return rows


def motion_table(shared: Path) -> ConfigTable:
    """MotionCNN on the vehicle, MTR in the cloud: the sizes and runtimes the authors use."""
    file = shared / "motion-models.csv"
    rows = []
    for r in read_csv(file):
        t_ms = float(r["runtime_ms"])
        common = {
            "task": "motion",
            "config": MOTION_CONFIGS[r["model"]],
            "t_exec_ms": t_ms,
            "statistic": "p99",
            "source": f"shared/reference/motion-models.csv: {r['model']} ({r['source']})",
        }
        if r["side"] == "vehicle":
            rows.append(
                ConfigRow(
                    **common,
                    model="motioncnn",
                    side="vehicle",
                    size_bits=0.0,
                    t_vehicle_ms=t_ms,
                    t_cloud_ms=0.0,
                )
            )
        else:
            rows.append(
                ConfigRow(
                    **common,
                    model="mtr",
                    side="cloud",
                    placement="tracks",
                    codec="raw",
                    size_bits=float(r["transport_size_p99_mb"]) * 1e6,
                    output_bits=float(r["output_size_p99_kb"]) * 1e3,
                )
            )
    origin = {"path": str(file), "sha256": file_sha256(file), "format": "motion-models-csv"}
    return ConfigTable(tuple(rows), {"origin": origin})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shared", type=Path, default=Path("../shared/reference"))
    parser.add_argument("--out", type=Path, default=Path("artifacts/reference"))
    args = parser.parse_args()
    os.chdir(ROOT)  # relative paths, as recorded in the tables' provenance, are repo-relative
    authors = args.out / AUTHORS_CSV
    shutil.copyfile(args.shared / AUTHORS_CSV, authors)  # the import's input, kept beside it
    write_config_table(args.out / "turbo-authors-configs.parquet", import_turbo_csv(authors))
    write_config_table(args.out / "motion-configs.parquet", motion_table(args.shared))
    write_accuracy_csv(args.out / "reference-accuracy.csv", accuracy_rows(args.shared))
    shutil.copyfile(
        args.shared / "paper-table1-efficientdet.csv", args.out / "paper-table1-efficientdet.csv"
    )


if __name__ == "__main__":
    main()
