"""`turbo-curves export --format turbo-runtime`: the TURBO authors' runtime inputs, read back
by a reader that follows docs/turbo-runtime-export.md ("What their runtime reads"), and the
folder's writing rules."""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from helpers import ReferenceTables, run

import curves.turbo_runtime as rt
from curves.build import write_bundle
from curves.bundle import Bundle
from curves.compile import Settings, compile_rows
from formats.tables import AccuracyRow, ConfigRow
from formats.windows import WINDOWS_SCHEMA, write_window_table

REFERENCE = Path(__file__).resolve().parents[1] / "artifacts" / "reference"
AUTHORS_CSV = REFERENCE / "turbo-authors-experiment-model-info.csv"
GRID = tuple(float(r) for r in range(0, 151, 10))
CAMERAS = {"front": 1, "front_left": 2, "front_right": 3, "side_left": 4, "side_right": 5}
COLUMNS = [
    "context",
    "camera_id",
    "window_start_idx",
    "window_end_idx",
    "window_start_us",
    "window_end_us",
    "mean_average_precision",
]

# --- a reader that follows the document ------------------------------------------------------


def their_files(window_size: int) -> dict[str, str]:
    """Configuration name -> file, as the document says `generate_filenames` builds them (the
    two uncompressed names coincide, so they share one file)."""
    d1 = f"efficientdet-d1/efficientdet-d1-window_size={window_size}.parquet"
    files = {"edd1-imgcompNone-inpcompNone": d1}
    for short, folder in (("edd2", "d2"), ("edd4", "d4"), ("edd6", "d6"), ("edd7x", "d7x")):
        model = f"efficientdet-{folder}"
        for level in ("50", "75", "90", "95", "PNG", None):
            for kind, name in (
                ("image", f"imgcomp{level}-inpcompNone"),
                ("inputs", f"imgcompNone-inpcomp{level}"),
            ):
                if level is None:
                    file = f"{model}-window_size={window_size}.parquet"
                else:
                    file = f"{model}-compress-{kind}-{level}-window_size={window_size}.parquet"
                files[f"{short}-{name}"] = f"{model}/{file}"
    return files


def read_their_way(folder: Path, window_size: int = 1) -> list[dict[str, Any]]:
    """Every file read with the seven columns, Utility as float32 with nulls as 1.0, labelled
    with its configuration name, left-joined with the CSV on Model."""
    with (folder / "experiment_model_info.csv").open(newline="") as f:
        table = list(csv.DictReader(f))
    rows = []
    for model, file in their_files(window_size).items():
        data = pq.read_table(folder / file, columns=COLUMNS).to_pylist()  # raises when missing
        for row in data:
            utility = row.pop("mean_average_precision")
            row["Utility"] = float(
                pa.scalar(1.0 if utility is None else utility, pa.float32()).as_py()
            )
            row["Model"] = model
            matches = [m for m in table if m["Model"] == model] or [{}]
            for match in matches:
                rows.append(
                    {
                        **row,
                        "size_mb": float(match["Network Transport Size [Mb]"]) if match else None,
                        "runtime_ms": float(match["Runtime [ms]"]) if match else None,
                    }
                )
    return rows


def their_static_curve(
    rows: Sequence[dict[str, Any]], camera: int, rtt_ms: float, slo_ms: float = 150.0
) -> list[tuple[float, float]]:
    """The allocator's staircase for a camera as the document describes it: static rows of the
    camera, runtime <= 150 ms, ED1 at 1 ms, b = size / (SLO - RTT - runtime) in Mbps, sorted by
    bandwidth, a step wherever the utility rises (the first from b = 0)."""
    points = []
    for r in rows:
        if (
            r["context"] is not None
            or r["window_start_idx"] is not None
            or r["camera_id"] != camera
        ):
            continue
        if r["runtime_ms"] is None or r["runtime_ms"] > 150.0:
            continue
        runtime = 1.0 if r["Model"] == "edd1-imgcompNone-inpcompNone" else r["runtime_ms"]
        slack = slo_ms - rtt_ms - runtime
        if slack <= 0:
            if r["size_mb"] != 0:
                continue
            bandwidth = 0.0
        else:
            bandwidth = r["size_mb"] / (slack / 1000)
        points.append((bandwidth, r["Utility"]))
    points.sort(key=lambda p: p[0])
    steps: list[tuple[float, float]] = []
    for bandwidth, utility in points:
        if not steps:
            steps.append((0.0, utility))
        elif utility > steps[-1][1]:
            steps.append((bandwidth, utility))
    return steps


# --- fixtures --------------------------------------------------------------------------------


def _bundle(
    path: Path, rows: Sequence[ConfigRow], accuracies: Sequence[AccuracyRow], windows: Any = None
) -> Path:
    write_bundle(path, compile_rows(rows, accuracies, Settings(rtt_ms=GRID)), [], windows=windows)
    return path


@pytest.fixture(scope="module")
def reference(reference_tables: ReferenceTables, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _bundle(tmp_path_factory.mktemp("rt") / "ref.curves.zip", *reference_tables)


def _window_rows(accuracies: Sequence[AccuracyRow]) -> pa.Table:
    """Two segments of two windows (size 20), each with its own accuracy for two
    configurations of front and one of side_left."""
    rows = []
    for window, (segment, start) in enumerate(
        [("seg-a", 0), ("seg-a", 20), ("seg-b", 0), ("seg-b", 20)]
    ):
        for service, config, accuracy in (
            ("front", "ed4-input-jpeg90", 0.30 + 0.01 * window),
            ("front", "ed1-vehicle", 0.20 + 0.01 * window),
            ("side_left", "ed2-input-png", 0.10 + 0.01 * window),
        ):
            rows.append(
                {
                    "window": window,
                    "segment": segment,
                    "start": start,
                    "service": service,
                    "config": config,
                    "accuracy": accuracy,
                }
            )
    return pa.Table.from_pylist(rows, schema=WINDOWS_SCHEMA)


def _export(
    capsys: pytest.CaptureFixture[str], bundle: Path, out: Path, *more: str
) -> tuple[int, str, str]:
    return run(capsys, "export", str(bundle), "--format", "turbo-runtime", "-o", str(out), *more)


# --- the mapping -----------------------------------------------------------------------------


def test_a_bundle_of_their_table_exports_their_table(
    reference: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "turbo-eval"
    code, stdout, err = _export(capsys, reference, out)
    assert code == 0, err
    assert "49 configurations" in stdout and "45 accuracy files" in stdout
    with AUTHORS_CSV.open(newline="") as f:
        theirs = [r for r in csv.reader(f) if r]
    with (out / "experiment_model_info.csv").open(newline="") as f:
        ours = list(csv.reader(f))
    assert ours[0] == theirs[0]
    assert [r[0] for r in ours[1:]] == [r[0] for r in theirs[1:]]  # names and order
    assert [(float(r[1]), float(r[2])) for r in ours[1:]] == [
        (float(r[1]), float(r[2])) for r in theirs[1:]
    ]
    # motion is the one thing left out, and said so
    assert "note: left out motion: their runtime hard-codes its motion curve" in err
    record = json.loads((out / rt.MANIFEST).read_text())
    assert record["kind"] == rt.KIND and record["window_sizes"] == [1]
    assert record["bundle"]["bundle_id"] == Bundle.load(reference).bundle_id
    assert len(record["files"]) == 46  # the CSV and the 45 accuracy files
    assert record["notes"] == [
        line.removeprefix("turbo-curves: note: ") for line in err.splitlines()
    ]


def test_their_reader_rebuilds_the_bundles_curves(
    reference: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "turbo-eval"
    assert _export(capsys, reference, out)[0] == 0
    rows = read_their_way(out)  # every file their reader opens is there
    bundle = Bundle.load(reference)
    for rtt in (0.0, 20.0, 50.0, 100.0):
        for curve in bundle.curves(rtt):
            if curve.service not in CAMERAS:
                continue
            theirs = their_static_curve(rows, CAMERAS[curve.service], rtt)
            ours = [(s.bandwidth_mbps, s.accuracy) for s in curve.steps]
            assert len(theirs) == len(ours), (curve.service, rtt)
            for (b1, u1), (b2, u2) in zip(theirs, ours, strict=True):
                # ours rounds b_c up to a whole bit/s, theirs does not
                assert b1 <= b2 * (1 + 1e-12) and (b2 - b1) * 1e6 < 1.0 + 1e-9 * b2 * 1e6
                assert u1 == pytest.approx(u2, abs=1e-6)


def test_per_window_accuracies_are_window_rows(
    reference_tables: ReferenceTables, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rows, accuracies = reference_tables
    table = _window_rows(accuracies)
    bundle = _bundle(
        tmp_path / "w.zip",
        rows,
        accuracies,
        (table, {"size": 20, "count": 4, "policy": "window20"}),
    )
    out = tmp_path / "turbo-eval"
    code, stdout, err = _export(capsys, bundle, out)
    assert code == 0, err
    assert "90 accuracy files (window sizes 1, 20)" in stdout
    assert "window_start_us and window_end_us are null" in err
    static = read_their_way(out, 1)
    assert all(r["context"] is None and r["window_start_idx"] is None for r in static)
    windowed = read_their_way(out, 20)
    base = {
        (c["service"], c["config"]): c["accuracy"]
        for c in Bundle.load(bundle).configurations.to_pylist()
    }
    jpeg90 = [
        r
        for r in windowed
        if r["Model"] == "edd4-imgcompNone-inpcomp90" and r["context"] is not None
    ]
    assert len(jpeg90) == 4 * 5  # every window, every camera
    for r in jpeg90:
        window = ["seg-a", "seg-b"].index(r["context"]) * 2 + r["window_start_idx"] // 20
        assert r["window_end_idx"] == r["window_start_idx"] + 19
        expected = (
            0.30 + 0.01 * window if r["camera_id"] == 1 else base["front_left", "ed4-input-jpeg90"]
        )
        assert r["Utility"] == pytest.approx(expected, abs=1e-6)
    png = [
        r
        for r in windowed
        if r["Model"] == "edd2-imgcompNone-inpcompPNG" and r["camera_id"] == 4 and r["context"]
    ]
    assert sorted(round(r["Utility"], 6) for r in png) == [0.1, 0.11, 0.12, 0.13]
    # the same table given as a `turbo-eval windows` file gives the same rows
    file = tmp_path / "windows.parquet"
    write_window_table(file, table, {"window_size": 20, "policy": "window20"})
    plain = _bundle(tmp_path / "plain.zip", rows, accuracies)
    out2 = tmp_path / "from-file"
    code, _, err = _export(capsys, plain, out2, "--window-accuracy", str(file))
    assert code == 0 and f"per-window accuracies from {file}" in err
    name = "efficientdet-d4/efficientdet-d4-compress-inputs-90-window_size=20.parquet"
    assert pq.read_table(out2 / name).equals(pq.read_table(out / name))


def test_what_their_layout_cannot_express_is_said(
    reference_tables: ReferenceTables, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rows, accuracies = reference_tables
    # front measured its own, larger ED4 input JPEG q90 payload; no JPEG q75 accuracy at all
    front = next(r for r in rows if r.config == "ed4-input-jpeg90")
    rows = (
        *rows,
        replace(front, service="front", size_bits=front.size_bits * 1.5, source="front's own"),
    )
    accuracies = tuple(a for a in accuracies if not a.config.endswith("jpeg75"))
    bundle = _bundle(tmp_path / "b.zip", rows, accuracies)
    out = tmp_path / "turbo-eval"
    code, _, err = _export(capsys, bundle, out)
    assert code == 0
    assert "the largest is written (ed4-input-jpeg90)" in err
    assert (
        "their read_parquet_data(window_size=1) opens 8 files this bundle has no configurations for"
        in err
    )
    with (out / "experiment_model_info.csv").open(newline="") as f:
        table = {r["Model"]: r for r in csv.DictReader(f)}
    assert float(
        table["edd4-imgcompNone-inpcomp90"]["Network Transport Size [Mb]"]
    ) == pytest.approx(1.63 * 1.5)
    assert not any("75" in name for name in table)


def test_a_bundle_their_runtime_cannot_read_is_refused(
    reference_tables: ReferenceTables, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rows, accuracies = reference_tables
    bundle = _bundle(
        tmp_path / "motion.zip", rows, [a for a in accuracies if a.service == "motion"]
    )
    code, out, err = _export(capsys, bundle, tmp_path / "out")
    assert code == 2 and out == "" and err.count("\n") == 1
    assert "nothing their runtime can read" in err
    assert not (tmp_path / "out").exists()


def test_runtime_names_are_the_inverse_of_the_import() -> None:
    row = {"model": "ed7x", "side": "cloud", "placement": "image", "codec": "png", "config": "x"}
    named = rt.runtime_config(row)
    assert isinstance(named, rt.RuntimeConfig) and named.model == "edd7x-imgcompPNG-inpcompNone"
    assert (
        named.file(1)
        == "efficientdet-d7x/efficientdet-d7x-compress-image-PNG-window_size=1.parquet"
    )
    raw = rt.runtime_config({**row, "placement": "input", "codec": "raw"})
    assert isinstance(raw, rt.RuntimeConfig) and raw.model == "edd7x-imgcompNone-inpcompNone"
    assert raw.file(20) == "efficientdet-d7x/efficientdet-d7x-window_size=20.parquet"
    assert isinstance(rt.runtime_config({**row, "codec": "float16"}), str)
    assert isinstance(rt.runtime_config({**row, "model": "ed3"}), str)
    assert isinstance(rt.runtime_config({**row, "model": "ed2", "side": "vehicle"}), str)
    assert set(rt.reader_files(1)) == set(their_files(1).values())


# --- writing the folder ----------------------------------------------------------------------


def _files(folder: Path) -> dict[Path, bytes]:
    return {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def _leftovers(folder: Path) -> list[str]:
    """Hidden names beside the export: temporary folders, locks."""
    return [p.name for p in folder.iterdir() if p.name.startswith(".")]


def test_an_export_replaces_a_previous_one_whole(
    reference: Path,
    reference_tables: ReferenceTables,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    out = tmp_path / "turbo-eval"
    assert _export(capsys, reference, out)[0] == 0
    (out / "stray.txt").write_text("from the old export")
    rows, accuracies = reference_tables
    other = _bundle(
        tmp_path / "other.zip", rows, [replace(a, accuracy=a.accuracy / 2) for a in accuracies]
    )
    assert _export(capsys, other, out)[0] == 0
    record = json.loads((out / rt.MANIFEST).read_text())
    assert record["bundle"]["bundle_id"] == Bundle.load(other).bundle_id
    assert not (out / "stray.txt").exists()  # the folder was replaced, not written into
    assert _leftovers(tmp_path) == []


def test_a_failed_export_leaves_the_previous_one(
    reference: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    out = tmp_path / "turbo-eval"
    assert _export(capsys, reference, out)[0] == 0
    before = _files(out)
    calls = []

    def full_disk(*args: Any, **kwargs: Any) -> None:
        calls.append(1)
        if len(calls) == 10:
            raise OSError(28, "No space left on device")
        return original(*args, **kwargs)

    original = pq.write_table
    monkeypatch.setattr(rt.pq, "write_table", full_disk)
    code, _, err = _export(capsys, reference, out)
    assert code == 2 and "No space left on device" in err and err.count("\n") == 1
    assert _files(out) == before
    assert _leftovers(tmp_path) == []


def test_the_folder_swap_without_an_exchange(
    reference: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import formats.atomic

    out = tmp_path / "turbo-eval"
    assert _export(capsys, reference, out)[0] == 0
    monkeypatch.setattr(formats.atomic, "exchange", lambda a, b: False)
    (out / "stray.txt").write_text("old")
    assert _export(capsys, reference, out)[0] == 0
    assert (out / rt.MANIFEST).is_file() and not (out / "stray.txt").exists()
    assert _leftovers(tmp_path) == []


def test_exchange_swaps_two_folders(tmp_path: Path) -> None:
    from formats.atomic import exchange

    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir()
    b.mkdir()
    (a / "x").write_text("a")
    (b / "x").write_text("b")
    if not exchange(a, b):
        pytest.skip("renameat2 RENAME_EXCHANGE is not offered here (the rename fallback is tested)")
    assert (a / "x").read_text() == "b" and (b / "x").read_text() == "a"


@pytest.mark.parametrize(
    "case", ["holds the bundle", "not an export", "a file", "a symlink", "hard link"]
)
def test_an_output_folder_that_must_not_be_replaced_is_refused(
    reference: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], case: str
) -> None:
    out = tmp_path / "out"
    bundle = reference
    if case == "holds the bundle":
        out.mkdir()
        bundle = out / "b.zip"
        bundle.write_bytes(reference.read_bytes())
        (out / rt.MANIFEST).write_text(json.dumps({"kind": rt.KIND}))
    elif case == "not an export":
        out.mkdir()
        (out / "notes.txt").write_text("mine")
    elif case == "a file":
        out.write_text("a file")
    elif case == "a symlink":
        (tmp_path / "real").mkdir()
        out.symlink_to(tmp_path / "real")
    else:  # an earlier export whose folder holds a hard link to the bundle
        assert _export(capsys, reference, out)[0] == 0
        os.link(reference, out / "linked.zip")
    before = sorted(str(p) for p in tmp_path.rglob("*"))
    code, stdout, err = _export(capsys, bundle, out)
    assert code == 2 and stdout == "" and err.count("\n") == 1
    assert sorted(str(p) for p in tmp_path.rglob("*")) == before


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--format", "turbo-runtime"], "needs -o DIR"),
        (["--format", "turbo-runtime", "--json", "-o", "x"], "--json means --format json"),
        (["--json", "--window-accuracy", "w.parquet"], "--window-accuracy applies to"),
    ],
)
def test_bad_export_options(
    reference: Path, capsys: pytest.CaptureFixture[str], argv: list[str], message: str
) -> None:
    code, out, err = run(capsys, "export", str(reference), *argv)
    assert code == 2 and out == "" and message in err and err.count("\n") == 1


def test_an_unknown_format_is_a_usage_error(
    reference: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_:
        run(capsys, "export", str(reference), "--format", "yaml")
    assert exit_.value.code == 2 and "invalid choice: 'yaml'" in capsys.readouterr().err


def test_window_rows_of_configurations_the_bundle_lacks_are_said(
    reference: Path,
    reference_tables: ReferenceTables,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    table = _window_rows(reference_tables[1])
    extra = pa.Table.from_pylist(
        [
            {
                "window": 0,
                "segment": "seg-a",
                "start": 0,
                "service": "rear",
                "config": "ed9-x",
                "accuracy": 0.5,
            }
        ],
        schema=WINDOWS_SCHEMA,
    )
    file = tmp_path / "w.parquet"
    write_window_table(file, pa.concat_tables([table, extra]), {"window_size": 20})
    code, _, err = _export(capsys, reference, tmp_path / "out", "--window-accuracy", str(file))
    assert code == 0
    assert (
        "left out window accuracies of 1 configurations the bundle does not have (rear/ed9-x)"
        in err
    )


def test_a_window_table_without_a_size_is_refused(
    reference: Path,
    reference_tables: ReferenceTables,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    file = tmp_path / "w.parquet"
    write_window_table(file, _window_rows(reference_tables[1]), {"policy": "window20"})
    code, _, err = _export(capsys, reference, tmp_path / "out", "--window-accuracy", str(file))
    assert code == 2 and "records no window size" in err and err.count("\n") == 1
