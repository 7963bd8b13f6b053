"""Configuration and accuracy tables: the authors' import, validation, round trips."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from curves.utility import critical_bandwidth
from formats.errors import FormatError
from formats.tables import (
    AccuracyRow,
    ConfigRow,
    ConfigTable,
    import_turbo_csv,
    read_accuracy_table,
    read_config_table,
    write_accuracy_csv,
    write_config_table,
)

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
    b_c = critical_bandwidth(row.size_bits, 150.0, row.t_exec_ms, 20.0)
    assert b_c / 1e6 == pytest.approx(694.7, abs=0.05)
    assert math.isinf(critical_bandwidth(row.size_bits, 150.0, row.t_exec_ms, 105.0))


def test_import_refuses_a_third_uncompressed_row(tmp_path: Path) -> None:
    text = AUTHORS_CSV.read_text() + "edd4-imgcompNone-inpcompNone,10.0,50.0\n"
    (tmp_path / "a.csv").write_text(text)
    with pytest.raises(FormatError, match="more than two uncompressed"):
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
    with pytest.raises(FormatError, match=r"a\.csv:2"):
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
    with pytest.raises(FormatError, match="unknown major"):
        read_config_table(tmp_path / "t.parquet")


def test_config_table_refuses_missing_columns_and_bad_values(tmp_path: Path) -> None:
    write_config_table(tmp_path / "t.parquet", import_turbo_csv(AUTHORS_CSV))
    table = pq.read_table(tmp_path / "t.parquet")
    pq.write_table(table.drop(["t_exec_ms"]), tmp_path / "missing.parquet")
    with pytest.raises(FormatError, match="missing columns t_exec_ms"):
        read_config_table(tmp_path / "missing.parquet")
    for value in (math.nan, -1.0):
        times = table["t_exec_ms"].to_pylist()
        times[3] = value
        bad = table.set_column(
            table.schema.get_field_index("t_exec_ms"), "t_exec_ms", pa.array(times)
        )
        pq.write_table(bad, tmp_path / "bad.parquet")
        with pytest.raises(FormatError, match="t_exec_ms is"):
            read_config_table(tmp_path / "bad.parquet")


def test_config_row_invariants() -> None:
    common = {
        "task": "detection",
        "model": "ed4",
        "t_exec_ms": 50.0,
        "statistic": "p99",
        "source": "test",
    }
    with pytest.raises(FormatError, match="sends 0 bits"):
        ConfigRow(config="x", side="cloud", size_bits=0.0, **common)
    with pytest.raises(FormatError, match="is not t_exec_ms"):
        ConfigRow(
            config="x", side="cloud", size_bits=1.0, t_vehicle_ms=1.0, t_cloud_ms=2.0, **common
        )
    row = ConfigRow(config="x", side="cloud", size_bits=1.0, **common)
    with pytest.raises(FormatError, match="duplicate configuration rows: x"):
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
    with pytest.raises(FormatError, match=match):
        read_accuracy_table(tmp_path / "a.csv")


def test_accuracy_table_missing_columns(tmp_path: Path) -> None:
    (tmp_path / "a.csv").write_text("service,config,accuracy\nfront,ed4,0.4\n")
    with pytest.raises(FormatError, match="missing columns source"):
        read_accuracy_table(tmp_path / "a.csv")


# --- lossless, source, metadata and column kinds ------------------------------------------


def _authors_table(tmp_path: Path) -> tuple[Path, pa.Table]:
    write_config_table(tmp_path / "t.parquet", import_turbo_csv(AUTHORS_CSV))
    return tmp_path / "t.parquet", pq.read_table(tmp_path / "t.parquet")


def test_lossless_is_derived_from_the_codec_when_not_given(tmp_path: Path) -> None:
    path, table = _authors_table(tmp_path)
    pq.write_table(table.drop(["lossless"]), path)
    rows = {r.config: r for r in read_config_table(path).rows}
    assert rows["ed4-image-jpeg50"].lossless is False
    assert rows["ed4-input-png"].lossless is True
    assert rows["ed4-image-raw"].lossless is True and rows["ed1-vehicle"].lossless is True
    common = {"task": "detection", "model": "x", "t_exec_ms": 5.0, "statistic": "p99"}
    cloud = ConfigRow(config="x", side="cloud", size_bits=1.0, source="s", **common)
    assert cloud.lossless is False  # a cloud row that names no codec may be lossy


def test_a_lossless_claim_that_contradicts_the_codec_is_refused(tmp_path: Path) -> None:
    path, table = _authors_table(tmp_path)
    configs, lossless = table["config"].to_pylist(), table["lossless"].to_pylist()
    claims = [c == "ed4-image-jpeg50" or v for c, v in zip(configs, lossless, strict=True)]
    index = table.schema.get_field_index("lossless")
    pq.write_table(table.set_column(index, "lossless", pa.array(claims, pa.bool_())), path)
    with pytest.raises(FormatError, match="ed4-image-jpeg50: lossless True contradicts codec"):
        read_config_table(path)
    with pytest.raises(FormatError, match="contradicts an on-vehicle row"):
        ConfigRow("detection", "v", "m", "vehicle", 0.0, 5.0, "p99", lossless=False, source="s")


def test_source_is_required(tmp_path: Path) -> None:
    path, table = _authors_table(tmp_path)
    pq.write_table(table.drop(["source"]), tmp_path / "none.parquet")
    with pytest.raises(FormatError, match="missing columns source"):
        read_config_table(tmp_path / "none.parquet")
    sources = table["source"].to_pylist()
    sources[4] = ""
    index = table.schema.get_field_index("source")
    pq.write_table(table.set_column(index, "source", pa.array(sources)), path)
    with pytest.raises(FormatError, match="ed2-image-jpeg75: source is empty"):
        read_config_table(path)


@pytest.mark.parametrize(
    ("meta", "match"),
    [
        (b"{not json", "'turbo' metadata: not JSON"),
        (b'["config-table"]', "'turbo' metadata is a JSON list, not an object"),
    ],
)
def test_config_table_metadata_must_be_a_json_object(
    tmp_path: Path, meta: bytes, match: str
) -> None:
    path, table = _authors_table(tmp_path)
    pq.write_table(table.replace_schema_metadata({b"turbo": meta}), path)
    with pytest.raises(FormatError, match=match):
        read_config_table(path)


def test_parquet_accuracy_of_the_wrong_kind(tmp_path: Path) -> None:
    rows = [{"service": "front", "config": "ed4", "accuracy": "0.49", "source": "published"}]
    pq.write_table(pa.Table.from_pylist(rows), tmp_path / "a.parquet")
    with pytest.raises(FormatError, match="column accuracy holds string, not numbers"):
        read_accuracy_table(tmp_path / "a.parquet")
    rows[0] |= {"accuracy": 0.49, "service": 7}
    pq.write_table(pa.Table.from_pylist(rows), tmp_path / "a.parquet")
    with pytest.raises(FormatError, match="column service holds int64, not strings"):
        read_accuracy_table(tmp_path / "a.parquet")


# --- the authors' two uncompressed rows ---------------------------------------------------


def _reordered(tmp_path: Path, order: str) -> Path:
    header, *lines = AUTHORS_CSV.read_text().splitlines()
    lines = sorted(lines, key=lambda line: line.split(",")[0]) if order == "sorted" else lines[::-1]
    (tmp_path / f"{order}.csv").write_text("\n".join([header, *lines]) + "\n")
    return tmp_path / f"{order}.csv"


def test_the_import_names_each_rows_line(authors: dict[str, ConfigRow]) -> None:
    assert authors["ed4-image-raw"].source.endswith(
        "line 15, first of two rows named 'edd4-imgcompNone-inpcompNone': the original image"
    )
    assert authors["ed4-input-raw"].source.endswith(
        "line 21, second of two rows named 'edd4-imgcompNone-inpcompNone': the preprocessed input"
    )
    assert authors["ed4-image-jpeg50"].source.endswith("line 17, 'edd4-imgcomp50-inpcompNone'")
    assert len({row.source for row in authors.values()}) == 49


def test_a_shuffled_csv_maps_the_same_or_fails(
    tmp_path: Path, authors: dict[str, ConfigRow]
) -> None:
    """Rows in another order give the same configurations while each pair keeps its order
    (the original image first); a pair whose first row is the smaller is refused."""
    shuffled = {r.config: r for r in import_turbo_csv(_reordered(tmp_path, "sorted")).rows}
    assert {c: (r.size_bits, r.t_exec_ms) for c, r in shuffled.items()} == {
        c: (r.size_bits, r.t_exec_ms) for c, r in authors.items()
    }
    assert shuffled["ed4-image-raw"].size_bits == 58.98e6
    with pytest.raises(
        FormatError,
        match=r"reversed\.csv:\d+: edd7x-imgcompNone-inpcompNone: the first uncompressed row "
        r"\(line \d+, 56\.62 Mb\) must be the original image, larger than the second",
    ):
        import_turbo_csv(_reordered(tmp_path, "reversed"))


def test_reference_artifacts_are_self_contained() -> None:
    """artifacts/reference/ holds byte-for-byte copies of its sources, and its tables record
    repo-relative origins with digests (regenerated by scripts/make_reference_artifacts.py)."""
    from formats.digest import file_sha256

    root = REFERENCE.parents[1]
    listed = {
        name: digest
        for digest, name in (
            line.split("  ") for line in (REFERENCE / "SHA256SUMS").read_text().splitlines()
        )
    }
    assert set(listed) == {
        "turbo-authors-experiment-model-info.csv",
        "paper-table1-efficientdet.csv",
        "efficientdet-coco-val2017-map.csv",
        "motion-models.csv",
    }
    readme = (REFERENCE / "README.md").read_text()
    for name, digest in listed.items():
        assert file_sha256(REFERENCE / name) == digest
        assert f"| `{name}` |" in readme
    for name in ("turbo-authors-configs.parquet", "motion-configs.parquet"):
        table = read_config_table(REFERENCE / name)
        origin = table.meta["origin"]
        assert origin["path"].startswith("artifacts/reference/")
        assert file_sha256(root / origin["path"]) == origin["sha256"]
        assert not any("shared/" in row.source for row in table.rows)
    motion = read_config_table(REFERENCE / "motion-configs.parquet").rows
    assert all("P99 t_exec (statistic p99): an ASSUMPTION" in row.source for row in motion)
