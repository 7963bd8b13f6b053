"""`turbo-curves`: the happy path, JSON shapes, and bad input (exit 2, nothing written)."""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest
from bundle_files import rewrite
from helpers import run

from curves.cli import main
from curves.errors import CurvesInputError
from formats.bundle import bundle_id

REFERENCE = Path(__file__).resolve().parents[1] / "artifacts" / "reference"
AUTHORS = REFERENCE / "turbo-authors-configs.parquet"
MOTION = REFERENCE / "motion-configs.parquet"
ACCURACY = REFERENCE / "reference-accuracy.csv"
BASE = [
    "--config-table",
    str(AUTHORS),
    "--config-table",
    str(MOTION),
    "--accuracy",
    str(ACCURACY),
    "--rtt",
    "0:100:10",
]


@pytest.fixture(scope="module")
def bundle(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("cli") / "demo.zip"
    assert main(["build", *BASE, "-o", str(path)]) == 0
    return path


def test_build_verify_show(bundle: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, "verify", str(bundle))
    assert code == 0 and "valid" in out
    code, out, _ = run(capsys, "show", str(bundle), "--rtt", "20")
    assert code == 0 and "ed4-input-jpeg90" in out and "27.395" in out
    assert out.splitlines()[0] == f"bundle {bundle_id(bundle)}"


def test_show_json_shape(bundle: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run(capsys, "show", str(bundle), "--rtt", "0.015s", "--json")
    shown = json.loads(out)
    assert (code, err) == (0, "")
    assert set(shown) == {"bundle_id", "rtt_ms", "services", "weak_rows", "notes"}
    assert shown["rtt_ms"] == 20.0 and shown["weak_rows"] == []
    # between grid points: said in the notes, as the text form's note line says it
    assert shown["notes"] == ["RTT 15 ms is between grid points: showing 20 ms"]
    code, out, err = run(capsys, "show", str(bundle), "--rtt", "15")
    assert err == "" and "note: RTT 15 ms is between grid points: showing 20 ms" in out
    assert json.loads(run(capsys, "show", str(bundle), "--rtt", "20", "--json")[1])["notes"] == []
    assert shown["bundle_id"] == bundle_id(bundle)
    assert [s["service"] for s in shown["services"]][-1] == "motion"
    for service in shown["services"]:
        assert set(service) == {"service", "steps"}
        assert service["steps"][0]["bandwidth_mbps"] == 0.0
        for step in service["steps"]:
            assert set(step) == {"config", "bandwidth_mbps", "utility"}
    motion = shown["services"][-1]["steps"]
    # 146.2 kbit / (0.250 - 0.04586 - 0.020) s
    assert motion[1]["bandwidth_mbps"] == math.ceil(146.2e3 / (0.25 - 0.04586 - 0.02)) / 1e6


def test_export_json(bundle: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, _ = run(capsys, "export", str(bundle), "--json", "-o", str(tmp_path / "b.json"))
    exported = json.loads((tmp_path / "b.json").read_text())
    assert code == 0
    assert set(exported) == {"manifest", "configurations", "steps", "dropped", "frontier"}
    assert exported["manifest"]["rtt_ms"] == [float(r) for r in range(0, 101, 10)]
    assert len(exported["frontier"][0]["choice"]) == 6
    # JSON is the default format; --format json and --json name it too
    for argv in ([], ["--format", "json"], ["--format", "json", "--json"]):
        code, out, err = run(capsys, "export", str(bundle), *argv)
        assert (code, err) == (0, "") and json.loads(out) == exported, argv
    with pytest.raises(SystemExit) as exc:
        main(["export", str(bundle), "--format", "csv"])
    assert exc.value.code == 2 and "invalid choice: 'csv'" in capsys.readouterr().err


def _weak(members: dict[str, bytes]) -> None:
    """Two weak rows in the manifest, as a --allow-weak build records them."""
    manifest = json.loads(members["manifest.json"])
    why = "n=30 samples, too few for a P99 at 99% confidence (459)"
    manifest["weak_rows"] = [
        {"service": s, "config": "ed1-vehicle", "stage": "infer/ed1", "why": why}
        for s in ("front", "side_left")
    ]
    members["manifest.json"] = json.dumps(manifest).encode()


def test_weak_rows_are_listed_once(
    bundle: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    weak = rewrite(bundle, tmp_path / "weak.zip", _weak)
    code, out, err = run(capsys, "show", str(weak), "--rtt", "20")
    assert (code, err) == (0, "")
    line = "  infer/ed1: n=30 samples, too few for a P99 at 99% confidence (459) (2 configurations)"
    assert out.splitlines().count(line) == 1
    assert "weak rows (built with --allow-weak): 2" in out and "note: 2 weak rows" not in out
    code, out, err = run(capsys, "verify", str(weak))  # counted, not listed again
    assert (code, err) == (0, "") and out.count("\n") == 1 and "2 weak rows" in out
    shown = json.loads(run(capsys, "show", str(weak), "--rtt", "20", "--json")[1])
    assert len(shown["weak_rows"]) == 2
    assert shown["notes"] == ["2 weak rows (too few samples/frames, noisy or interfered)"]
    assert len(json.loads(run(capsys, "verify", str(weak), "--json")[1])["weak_rows"]) == 2


def test_verify_json(bundle: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run(capsys, "verify", str(bundle), "--json")
    report = json.loads(out)
    assert (code, err) == (0, "")
    assert report == {
        "bundle": str(bundle),
        "valid": True,
        "bundle_id": bundle_id(bundle),
        "schema_version": "2.0.0",
        "services": ["front", "front_left", "front_right", "side_left", "side_right", "motion"],
        "rtt_ms": [float(r) for r in range(0, 101, 10)],
        "weak_rows": [],
    }
    code, out, err = run(capsys, "verify", str(_tampered(bundle, tmp_path)), "--json")
    report = json.loads(out)
    assert (code, err, report["valid"]) == (1, "", False)
    assert "steps.parquet does not match its SHA-256" in report["error"]


def test_plot(bundle: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, _, _ = run(capsys, "plot", str(bundle), "--rtt", "20", "-o", str(tmp_path / "c.png"))
    assert code == 0 and (tmp_path / "c.png").read_bytes()[:4] == b"\x89PNG"


def test_import_turbo_csv(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = REFERENCE / "turbo-authors-experiment-model-info.csv"
    code, out, _ = run(capsys, "import-turbo-csv", str(src), "-o", str(tmp_path / "t.parquet"))
    assert code == 0 and "49 configurations" in out
    assert pq.read_table(tmp_path / "t.parquet").num_rows == 49


def test_rtt_past_the_slo_is_not_an_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "b.zip"
    code, _, _ = run(capsys, "build", *BASE, "--rtt", "100:300:100", "-o", str(out))
    assert code == 0
    code, shown, _ = run(capsys, "show", str(out), "--rtt", "300", "--json")
    assert all(len(s["steps"]) == 1 for s in json.loads(shown)["services"])


# --- bad input ----------------------------------------------------------------------------


def _config_table(tmp_path: Path, edit: str) -> Path:
    table = pq.read_table(AUTHORS)
    meta = json.loads(table.schema.metadata[b"turbo"])
    turbo = json.dumps(meta).encode()
    if edit == "major":
        turbo = json.dumps(meta | {"schema_version": "2.0.0"}).encode()
    elif edit == "notjson":
        turbo = b"{" + turbo
    elif edit == "list":
        turbo = json.dumps([meta]).encode()
    elif edit in ("jpeglossless", "nosource"):
        name, value = ("lossless", True) if edit == "jpeglossless" else ("source", "")
        values = table[name].to_pylist()
        values[table["config"].to_pylist().index("ed4-image-jpeg50")] = value
        table = table.set_column(table.schema.get_field_index(name), name, pa.array(values))
    elif edit == "columns":
        table = table.drop(["size_bits"])
    else:
        values = table["t_exec_ms" if edit == "nan" else "size_bits"].to_pylist()
        values[5] = float("nan") if edit == "nan" else -1.0
        name = "t_exec_ms" if edit == "nan" else "size_bits"
        table = table.set_column(table.schema.get_field_index(name), name, pa.array(values))
    path = tmp_path / f"{edit}.parquet"
    pq.write_table(table.replace_schema_metadata({b"turbo": turbo}), path)
    return path


def _accuracy_strings(tmp_path: Path) -> Path:
    """A Parquet accuracy table whose accuracies are text."""
    table = pacsv.read_csv(ACCURACY)
    index = table.schema.get_field_index("accuracy")
    table = table.set_column(index, "accuracy", pc.cast(table["accuracy"], pa.string()))
    pq.write_table(table, tmp_path / "acc.parquet")
    return tmp_path / "acc.parquet"


def _profile_with_major_2(tmp_path: Path) -> Path:
    from formats.profile import SAMPLE_SCHEMA, STAGE_SCHEMA, write_profile

    path = tmp_path / "p.parquet"
    write_profile(path, STAGE_SCHEMA.empty_table(), SAMPLE_SCHEMA.empty_table(), {"role": "all"})
    table = pq.read_table(path)
    meta = json.loads(table.schema.metadata[b"turbo"]) | {"schema_version": "2.0.0"}
    pq.write_table(table.replace_schema_metadata({b"turbo": json.dumps(meta)}), path)
    return path


def _duplicate_accuracy(tmp_path: Path) -> Path:
    path = tmp_path / "dup.csv"
    lines = ACCURACY.read_text().splitlines()
    path.write_text("\n".join([*lines, lines[1]]) + "\n")
    return path


@pytest.mark.parametrize(
    ("case", "match"),
    [
        ("config-major", "unknown major"),
        ("config-columns", "missing columns size_bits"),
        ("config-nan", "t_exec_ms is"),
        ("config-negative", "size_bits is -1.0"),
        ("config-notjson", "'turbo' metadata: not JSON"),
        ("config-list", "'turbo' metadata is a JSON list, not an object"),
        ("config-jpeglossless", "ed4-image-jpeg50: lossless True contradicts codec jpeg50"),
        ("config-nosource", "ed4-image-jpeg50: source is empty"),
        ("twice-config-table", "ed1-vehicle: given by two inputs ("),
        ("accuracy-strings", "column accuracy holds string, not numbers"),
        ("profile-major", "unknown major"),
        ("duplicate-accuracy", "duplicate accuracy rows"),
        ("slo-zero", "SLO of detection must be positive"),
        ("slo-negative", "SLO of motion must be positive"),
        ("slo-garbage", "is not a duration"),
        ("rtt-negative", "starts below 0 ms"),
        ("rtt-empty", "is empty"),
        ("rtt-malformed", "neither a value nor START:STOP:STEP"),
        ("weight", "--weight 'front=-1'"),
        ("weight-service", "unknown service rear"),
        ("no-config", "give --config-table"),
        ("missing-file", "no such file"),
    ],
)
def test_build_bad_input(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], case: str, match: str
) -> None:
    argv = ["build", *BASE]
    kind, _, detail = case.partition("-")
    if kind == "config":
        argv = [
            "build",
            "--config-table",
            str(_config_table(tmp_path, detail)),
            "--accuracy",
            str(ACCURACY),
        ]
    extra = {
        "profile-major": ["--vehicle-profile", str(_profile_with_major_2(tmp_path))]
        if case == "profile-major"
        else [],
        "duplicate-accuracy": ["--accuracy", str(_duplicate_accuracy(tmp_path))]
        if case == "duplicate-accuracy"
        else [],
        "accuracy-strings": ["--accuracy", str(_accuracy_strings(tmp_path))]
        if case == "accuracy-strings"
        else [],
        "twice-config-table": ["--config-table", str(AUTHORS)],
        "slo-zero": ["--slo", "detection=0ms"],
        "slo-negative": ["--slo", "motion=-1s"],
        "slo-garbage": ["--slo", "motion=soon"],
        "rtt-negative": ["--rtt=-5:10:1"],
        "rtt-empty": ["--rtt", "10:5:1"],
        "rtt-malformed": ["--rtt", "0:10"],
        "weight": ["--weight", "front=-1"],
        "weight-service": ["--weight", "rear=2"],
        "missing-file": ["--config-table", str(tmp_path / "nope.parquet")],
    }.get(case, [])
    if case == "no-config":
        argv = ["build", "--accuracy", str(ACCURACY)]
    out = tmp_path / "out" / "b.zip"
    code, _, err = run(capsys, *argv, *extra, "-o", str(out))
    assert code == 2
    assert err.startswith("turbo-curves: error: ") and err.count("\n") == 1, err
    assert match in err
    assert not out.exists() and not any((tmp_path / "out").glob("*"))


def test_argparse_errors_are_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["build", "--statistic", "p42", "-o", "x.zip", "--accuracy", "a.csv"])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and err.count("\n") == 1 and "p42" in err


def _tampered(bundle: Path, tmp_path: Path) -> Path:
    def flip_a_byte(members: dict[str, bytes]) -> None:
        blob = bytearray(members["steps.parquet"])
        blob[len(blob) // 2] ^= 0xFF
        members["steps.parquet"] = bytes(blob)

    return rewrite(bundle, tmp_path / "tampered.zip", flip_a_byte)


def test_tampered_bundle(bundle: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    tampered = _tampered(bundle, tmp_path)
    code, _, err = run(capsys, "verify", str(tampered))
    assert code == 1 and "steps.parquet does not match its SHA-256" in err
    assert err.count("\n") == 1
    for argv in (
        ["show", str(tampered), "--rtt", "20"],
        ["export", str(tampered), "--json"],
        ["plot", str(tampered), "--rtt", "20", "-o", str(tmp_path / "c.png")],
    ):
        code, out, err = run(capsys, *argv)
        assert code == 2 and err.startswith("turbo-curves: error: ") and out == ""
    assert not (tmp_path / "c.png").exists()


@pytest.mark.parametrize("argv", [["--rtt", "500"], ["--rtt", "-1"], ["--rtt", "x"]])
def test_show_bad_rtt(bundle: Path, capsys: pytest.CaptureFixture[str], argv: list[str]) -> None:
    code, _, err = run(capsys, "show", str(bundle), *argv)
    assert code == 2 and err.startswith("turbo-curves: error: ")


def test_plot_unknown_format(
    bundle: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, _, err = run(capsys, "plot", str(bundle), "--rtt", "20", "-o", str(tmp_path / "c.xyz"))
    assert code == 2 and "unknown image format" in err and not (tmp_path / "c.xyz").exists()


def _slo_edited(members: dict[str, bytes]) -> None:
    """The manifest is not digested: a changed SLO loads, but its curves no longer follow."""
    manifest = json.loads(members["manifest.json"])
    manifest["slo_ms"]["detection"] = 140.0
    members["manifest.json"] = json.dumps(manifest).encode()


def _garbage_member(members: dict[str, bytes]) -> None:
    members["steps.parquet"] = b"garbage"
    manifest = json.loads(members["manifest.json"])
    manifest["members"]["steps.parquet"]["sha256"] = hashlib.sha256(b"garbage").hexdigest()
    members["manifest.json"] = json.dumps(manifest).encode()


def _string_members(members: dict[str, bytes]) -> None:
    manifest = json.loads(members["manifest.json"])
    manifest["members"] = {name: "sha256" for name in manifest["members"]}
    members["manifest.json"] = json.dumps(manifest).encode()


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (_slo_edited, "SLO of service front differs from its task detection's"),
        (_garbage_member, "steps.parquet is not a readable Parquet table"),
        (_string_members, "manifest members is not an object"),
    ],
)
def test_every_command_refuses_a_bundle_that_fails_verify(
    bundle: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    change: Callable[[dict[str, bytes]], None],
    match: str,
) -> None:
    """verify: one line, exit 1; show, export and plot: one line, exit 2, nothing written."""
    edited = rewrite(bundle, tmp_path / "edited.zip", change)
    code, _, err = run(capsys, "verify", str(edited))
    assert code == 1 and err.count("\n") == 1 and match in err, err
    for argv in (
        ["show", str(edited), "--rtt", "20"],
        ["show", str(edited), "--rtt", "20", "--json"],
        ["export", str(edited), "--json", "-o", str(tmp_path / "b.json")],
        ["plot", str(edited), "--rtt", "20", "-o", str(tmp_path / "c.png")],
    ):
        code, out, err = run(capsys, *argv)
        assert code == 2 and out == "" and err.count("\n") == 1, (argv, err)
        assert err.startswith("turbo-curves: error: ") and match in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["edited.zip"]


def test_plot_service_curves_api(bundle: Path, tmp_path: Path) -> None:
    """The plot is importable, carries the accuracy provenance and is written atomically."""
    from curves.bundle import Bundle
    from curves.plot import plot_service_curves

    loaded = Bundle.load(bundle)
    assert plot_service_curves(loaded, 15, tmp_path / "c.svg", xscale="linear") == 20.0
    svg = (tmp_path / "c.svg").read_text()
    assert "Service utility curves at RTT 20 ms" in svg
    assert "a stand-in, not the paper" in svg and "Accuracies of 247 configurations" in svg
    with pytest.raises(CurvesInputError, match="unknown image format 'xyz'"):
        plot_service_curves(loaded, 20, tmp_path / "c.xyz")
    assert [p.name for p in tmp_path.iterdir()] == ["c.svg"]
