"""Configuration and accuracy tables: the authors' import, validation, round trips."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from curves.errors import CurvesInputError
from curves.tables import (
    AccuracyRow,
    ConfigRow,
    ConfigTable,
    import_turbo_csv,
    read_accuracy_table,
    read_config_table,
    write_accuracy_csv,
    write_config_table,
)
from curves.utility import critical_bandwidth

REFERENCE = Path(__file__).resolve().parents[1] / "artifacts" / "reference"
AUTHORS_CSV = REFERENCE / "turbo-authors-experiment-model-info.csv"


@pytest.fixture(scope="module")
def authors() -> dict[str, ConfigRow]:
    return {row.config: row for row in import_turbo_csv(AUTHORS_CSV).rows}


def test_import_maps_all_49_rows_to_unique_ids(authors: dict[str, ConfigRow]) -> None:
    assert len(authors) == 49
    models = ("ed2", "ed4", "ed6", "ed7x")
    codecs = ("raw", "png", "jpeg95", "jpeg90", "jpeg75", "jpeg50")
    expected = {"ed1-vehicle"} | {
        f"{m}-{p}-{c}" for m in models for p in ("image", "input") for c in codecs
    }
    assert set(authors) == expected


@pytest.mark.parametrize(
    ("config", "size_mb", "t_ms", "lossless"),
    [
        ("ed4-image-jpeg50", 1.89, 92.4, False),
        ("ed4-input-jpeg90", 1.63, 70.5, False),
        ("ed4-image-png", 33.82, 284.0, True),
        ("ed4-image-raw", 58.98, 45.1, True),  # first uncompressed edd4 row
        ("ed4-input-raw", 25.17, 55.0, True),  # second
        ("ed2-input-raw", 14.16, 43.2, True),
        ("ed7x-input-png", 21.67, 300.5, True),
    ],
)
def test_import_row_values(
    authors: dict[str, ConfigRow], config: str, size_mb: float, t_ms: float, lossless: bool
) -> None:
    row = authors[config]
    assert row.size_bits == pytest.approx(size_mb * 1e6, abs=0.5)  # Mb are megabits
    assert row.t_exec_ms == t_ms
    assert (row.t_vehicle_ms, row.t_cloud_ms) == (None, None)  # a total, not split
    assert row.lossless is lossless
    assert (row.side, row.task, row.statistic) == ("cloud", "detection", "p99")


def test_import_on_vehicle_row(authors: dict[str, ConfigRow]) -> None:
    row = authors["ed1-vehicle"]
    assert (row.side, row.size_bits, row.t_exec_ms, row.t_vehicle_ms) == (
        "vehicle",
        0.0,
        135.6,
        135.6,
    )


def test_hand_computed_critical_bandwidth(authors: dict[str, ConfigRow]) -> None:
    """58.98 Mb / (0.150 - 0.020 - 0.0451) s = 694.7 Mbps (issue 3)."""
    row = authors["ed4-image-raw"]
    b_c = critical_bandwidth(row.size_bits, 0.150, row.t_exec_ms / 1e3, 0.020)
    assert b_c / 1e6 == pytest.approx(694.7, abs=0.05)
    assert math.isinf(critical_bandwidth(row.size_bits, 0.150, row.t_exec_ms / 1e3, 0.105))


def test_import_refuses_a_third_uncompressed_row(tmp_path: Path) -> None:
    text = AUTHORS_CSV.read_text() + "edd4-imgcompNone-inpcompNone,10.0,50.0\n"
    (tmp_path / "a.csv").write_text(text)
    with pytest.raises(CurvesInputError, match="more than two uncompressed"):
        import_turbo_csv(tmp_path / "a.csv")


@pytest.mark.parametrize(
    "line",
    [
        "edd4-imgcompNone-inpcomp90,-1.0,50.0",
        "edd4-imgcompNone-inpcomp90,nan,50.0",
        "resnet-imgcomp90,1.0,50.0",
        "edd4-imgcompWEBP-inpcompNone,1.0,50.0",
    ],
)
def test_import_refuses_bad_rows(tmp_path: Path, line: str) -> None:
    (tmp_path / "a.csv").write_text("Model,Network Transport Size [Mb],Runtime [ms]\n" + line)
    with pytest.raises(CurvesInputError, match=r"a\.csv:2"):
        import_turbo_csv(tmp_path / "a.csv")


def test_config_table_round_trip(tmp_path: Path) -> None:
    table = import_turbo_csv(AUTHORS_CSV)
    write_config_table(tmp_path / "t.parquet", table)
    back = read_config_table(tmp_path / "t.parquet")
    assert back.rows == table.rows
    assert back.meta["kind"] == "config-table"
    assert back.meta["origin"]["sha256"] == table.meta["origin"]["sha256"]


def _rewrite_meta(path: Path, **changes: object) -> None:
    table = pq.read_table(path)
    meta = json.loads(table.schema.metadata[b"turbo"]) | changes
    pq.write_table(table.replace_schema_metadata({b"turbo": json.dumps(meta)}), path)


def test_config_table_refuses_unknown_major(tmp_path: Path) -> None:
    write_config_table(tmp_path / "t.parquet", import_turbo_csv(AUTHORS_CSV))
    _rewrite_meta(tmp_path / "t.parquet", schema_version="2.0.0")
    with pytest.raises(CurvesInputError, match="unknown major"):
        read_config_table(tmp_path / "t.parquet")


def test_config_table_refuses_missing_columns_and_bad_values(tmp_path: Path) -> None:
    write_config_table(tmp_path / "t.parquet", import_turbo_csv(AUTHORS_CSV))
    table = pq.read_table(tmp_path / "t.parquet")
    pq.write_table(table.drop(["t_exec_ms"]), tmp_path / "missing.parquet")
    with pytest.raises(CurvesInputError, match="missing columns t_exec_ms"):
        read_config_table(tmp_path / "missing.parquet")
    for value in (math.nan, -1.0):
        times = table["t_exec_ms"].to_pylist()
        times[3] = value
        bad = table.set_column(
            table.schema.get_field_index("t_exec_ms"), "t_exec_ms", pa.array(times)
        )
        pq.write_table(bad, tmp_path / "bad.parquet")
        with pytest.raises(CurvesInputError, match="t_exec_ms is"):
            read_config_table(tmp_path / "bad.parquet")


def test_config_row_invariants() -> None:
    common = {"task": "detection", "model": "ed4", "t_exec_ms": 50.0, "statistic": "p99"}
    with pytest.raises(CurvesInputError, match="sends 0 bits"):
        ConfigRow(config="x", side="cloud", size_bits=0.0, **common)
    with pytest.raises(CurvesInputError, match="is not t_exec_ms"):
        ConfigRow(
            config="x", side="cloud", size_bits=1.0, t_vehicle_ms=1.0, t_cloud_ms=2.0, **common
        )
    row = ConfigRow(config="x", side="cloud", size_bits=1.0, **common)
    with pytest.raises(CurvesInputError, match="duplicate configuration rows: x"):
        ConfigTable((row, row))


def test_accuracy_csv_and_parquet(tmp_path: Path) -> None:
    rows = [
        AccuracyRow("front", "ed4", 0.49, "published", "COCO stand-in"),
        AccuracyRow("front", "ed4-input-jpeg90", 0.48, "assumed"),
    ]
    write_accuracy_csv(tmp_path / "a.csv", rows)
    assert read_accuracy_table(tmp_path / "a.csv") == tuple(rows)
    pq.write_table(pa.Table.from_pylist([r.__dict__ for r in rows]), tmp_path / "a.parquet")
    assert read_accuracy_table(tmp_path / "a.parquet") == tuple(rows)


@pytest.mark.parametrize(
    ("body", "match"),
    [
        (
            "front,ed4,0.49,published\nfront,ed4,0.5,measured\n",
            "duplicate accuracy rows: front/ed4",
        ),
        ("front,ed4,0.49,guessed\n", "source 'guessed'"),
        ("front,ed4,0.49,inherited\n", "set by the compiler"),
        ("front,ed4,nan,measured\n", "missing value"),
        ("front,ed4,,measured\n", "missing value"),
        ("front,ed4,-0.1,measured\n", "accuracy is -0.1"),
    ],
)
def test_accuracy_table_refusals(tmp_path: Path, body: str, match: str) -> None:
    (tmp_path / "a.csv").write_text("service,config,accuracy,source\n" + body)
    with pytest.raises(CurvesInputError, match=match):
        read_accuracy_table(tmp_path / "a.csv")


def test_accuracy_table_missing_columns(tmp_path: Path) -> None:
    (tmp_path / "a.csv").write_text("service,config,accuracy\nfront,ed4,0.4\n")
    with pytest.raises(CurvesInputError, match="missing columns source"):
        read_accuracy_table(tmp_path / "a.csv")
