"""Regenerate artifacts/reference/ from shared/reference/ (see artifacts/reference/README.md).

The source CSVs are copied byte for byte into artifacts/reference/ first, and everything else
is made from those copies, so the folder is self-contained and records repo-relative paths.

.venv/bin/python scripts/make_reference_artifacts.py [--shared DIR] [--out DIR]
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
from pathlib import Path

from formats import toml
from formats.atomic import atomic_output
from formats.digest import file_sha256
from formats.tables import (
    AccuracyRow,
    ConfigRow,
    ConfigTable,
    import_turbo_csv,
    write_accuracy_csv,
    write_config_table,
)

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
COCO_CSV = "efficientdet-coco-val2017-map.csv"
MOTION_CSV = "motion-models.csv"
PAPER_TABLE1_CSV = "paper-table1-efficientdet.csv"
COPIED = (AUTHORS_CSV, PAPER_TABLE1_CSV, COCO_CSV, MOTION_CSV)
"""Copied byte for byte from shared/reference/, so that artifacts/reference/ is
self-contained: the tables below are made from these copies and record their repo-relative
paths (and SHA256SUMS their digests)."""
MOTION_RUNTIME_ASSUMPTION = (
    "runtime_ms taken as the P99 t_exec (statistic p99): an ASSUMPTION, the source says only "
    "'runtime'"
)
MOTION_SERVICE = "motion"
MOTION_CONFIGS = {"MotionCNN": "motioncnn-vehicle", "MotionTransformer": "mtr-tracks-raw"}


def detection_models() -> tuple[list[str], list[str], list[str], dict[str, str]]:
    """Camera services, vehicle and cloud models, and each model's architecture: the catalog."""
    catalog = toml.loads(CATALOG.read_text(encoding="utf-8"))
    task = catalog["tasks"]["detection"]
    cameras = [s for s, e in catalog["services"].items() if e["task"] == "detection"]
    arch = {k: v["architecture"] for k, v in catalog["models"].items()}
    return cameras, task["vehicle"], task["cloud"], arch


def read_csv(path: Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def accuracy_rows(reference: Path) -> list[AccuracyRow]:
    """The demo accuracy table from the copies of the COCO and motion CSVs in `reference`."""
    coco = {r["effdet_name"]: float(r["coco_val2017_map"]) for r in read_csv(reference / COCO_CSV)}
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
    for r in read_csv(reference / MOTION_CSV):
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


def motion_table(reference: Path) -> ConfigTable:
    """MotionCNN on the vehicle, MTR in the cloud: the sizes and runtimes the authors use,
    from the copy of motion-models.csv in `reference` (a repo-relative path)."""
    file = reference / MOTION_CSV
    rows = []
    for r in read_csv(file):
        t_ms = float(r["runtime_ms"])
        common = {
            "task": "motion",
            "config": MOTION_CONFIGS[r["model"]],
            "t_exec_ms": t_ms,
            "statistic": "p99",
            "source": f"{file}: {r['model']} ({r['source']}); {MOTION_RUNTIME_ASSUMPTION}",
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
    out: Path = args.out
    for name in COPIED:  # the inputs, kept beside what is made from them
        shutil.copyfile(args.shared / name, out / name)
    write_config_table(out / "turbo-authors-configs.parquet", import_turbo_csv(out / AUTHORS_CSV))
    write_config_table(out / "motion-configs.parquet", motion_table(out))
    write_accuracy_csv(out / "reference-accuracy.csv", accuracy_rows(out))
    sums = "".join(f"{file_sha256(out / name)}  {name}\n" for name in COPIED)
    with atomic_output(out / "SHA256SUMS") as tmp:
        tmp.write_text(sums, encoding="utf-8")


if __name__ == "__main__":
    main()
