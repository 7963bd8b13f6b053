"""`turbo-profile compare`: a profile against itself, against a slower copy, thresholds, nulls
on one side, and bad specs (one line, exit 2)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pyarrow as pa
import pytest

from formats.profile import SAMPLE_SCHEMA, STAGE_SCHEMA, read_profile, write_profile
from profiler.cli import main
from profiler.compare import Change, CompareError, Threshold, compare

TINY = str(Path(__file__).parent / "data" / "tiny_catalog.toml")
TIME_COLUMNS = ("mean_ms", "std_ms", "min_ms", "p50_ms", "p90_ms", "p99_ms", "max_ms")


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    try:
        code = main(["compare", *argv])
    except SystemExit as exc:  # argument errors exit from the parser
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def measured(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real profile: the tiny catalog's `side` service on the vehicle, 2 built-in frames."""
    out = tmp_path_factory.mktemp("measured") / "side.parquet"
    argv = ["--catalog", TINY, "--services", "side", "--role", "vehicle", "--builtin-frames", "2"]
    assert main([*argv, "--samples", "6", "--warmup", "1", "--quiet", "--out", str(out)]) == 0
    return out


def _copy(source: Path, target: Path, change: dict[str, Any] | None = None, factor: float = 1.0):
    """`source` written again at `target`, with the time columns of stages of op `change`
    multiplied by `factor` (the samples sidecar kept as it was)."""
    profile = read_profile(source)
    rows = []
    for row in profile.stages.values():
        row = dict(row)
        if change is not None and row["op"] == change["op"]:
            for col in (*TIME_COLUMNS, "p99_upper_ms"):
                if row[col] is not None:
                    row[col] *= factor
        rows.append(row)
    write_profile(
        target,
        pa.Table.from_pylist(rows, schema=STAGE_SCHEMA),
        profile.samples(),
        {k: v for k, v in profile.meta.items() if k != "samples"},
    )
    return target


def test_a_profile_against_itself_changes_nothing(measured, capsys):
    code, out, err = _run(capsys, str(measured), str(measured), "--fail-on", "p99_ms:+0%", "--json")
    assert (code, err) == (0, "")
    report = json.loads(out)
    assert report["crossed"] == [] and report["thresholds"] == ["p99_ms:+0%"]
    assert report["stages"] and report["configurations"]
    for row in report["stages"] + report["configurations"]:
        for change in row["columns"].values():
            both_null = change["a"] is None and change["b"] is None
            assert both_null or (change["change"] == 0 and change["relative"] == 0), row
    # 6 samples: no P99 bound on either side, so that column is null on both
    infer = next(r for r in report["stages"] if r["id"] == "infer/v0")
    assert infer["columns"]["p99_upper_ms"] == {
        "a": None,
        "b": None,
        "change": None,
        "relative": None,
    }


def test_ten_percent_slower_inference_fails_the_gate(measured, tmp_path, capsys):
    slower = _copy(measured, tmp_path / "slower.parquet", {"op": "infer"}, 1.1)
    code, out, _ = _run(capsys, str(measured), str(slower), "--fail-on", "p99_ms:+5%")
    assert code == 1
    assert "infer/v0" in out and "+10.0%" in out and "<- p99_ms:+5%" in out
    assert out.rstrip().splitlines()[-1].endswith("cross p99_ms:+5%")
    code, out, _ = _run(capsys, str(measured), str(slower), "--fail-on", "p99_ms:+5%", "--json")
    crossed = json.loads(out)["crossed"]
    # the stage, and the vehicle side of the configuration that runs it
    assert {(c["id"], c["side"]) for c in crossed} == {
        ("infer/v0", None),
        ("side/v0-vehicle", "vehicle"),
    }
    stage = next(c for c in crossed if c["side"] is None)
    assert stage["relative"] == pytest.approx(0.1)
    # faster is not slower; a 15% gate is not crossed by 10%; either direction is
    assert _run(capsys, str(slower), str(measured), "--fail-on", "p99_ms:+5%")[0] == 0
    assert _run(capsys, str(measured), str(slower), "--fail-on", "p99_ms:+15%")[0] == 0
    assert _run(capsys, str(slower), str(measured), "--fail-on", "p99_ms:5%")[0] == 1
    assert _run(capsys, str(slower), str(measured), "--fail-on", "p99_ms:-5%")[0] == 1
    # no gate: the table, exit 0
    code, out, _ = _run(capsys, str(measured), str(slower))
    assert code == 0 and "no --fail-on thresholds" in out


def _synthetic(path: Path, upper: float | None, ed4: bool = True) -> Path:
    """A cloud profile of one configuration (decode, infer/ed4) with a P99 bound of `upper`."""

    def timed(stage_id: str, op: str, p99: float, bound: float | None) -> dict[str, Any]:
        times = dict.fromkeys(TIME_COLUMNS, p99)
        return {"stage_id": stage_id, "op": op, "params": "{}", "requested": 500, "n": 500,
                "warmup": 5, **times, "p99_upper_ms": bound}  # fmt: skip

    rows = [timed("decode/jpeg90/input1024@front", "decode", 4.0, 4.5)]
    if ed4:
        rows.append(timed("infer/ed4", "infer", 30.0, upper))
    configurations = [
        {
            "service": "front",
            "config": "ed4-input-jpeg90",
            "model": "ed4",
            "side": "cloud",
            "stages": [
                {"stage_id": "decode/jpeg90/input1024@front", "side": "cloud"},
                {"stage_id": "infer/ed4", "side": "cloud"},
            ],
        }
    ]
    write_profile(
        path,
        pa.Table.from_pylist(rows, schema=STAGE_SCHEMA),
        SAMPLE_SCHEMA.empty_table(),
        {"role": "cloud", "configurations": configurations},
    )
    return path


def test_a_value_on_one_side_only_crosses(tmp_path, capsys):
    a = _synthetic(tmp_path / "a.parquet", None)
    b = _synthetic(tmp_path / "b.parquet", 31.0)
    gate = "p99_upper_ms:+5%"
    code, out, _ = _run(capsys, str(a), str(b), "--fail-on", gate, "--json")
    assert code == 1
    crossed = json.loads(out)["crossed"]
    assert [(c["id"], c["a"], c["b"]) for c in crossed] == [
        ("infer/ed4", None, 31.0),
        ("front/ed4-input-jpeg90", None, 35.5),  # the cloud side's sum: 4.5 + 31.0
    ]
    # a stage one profile lacks is a null there too
    c = _synthetic(tmp_path / "c.parquet", 31.0, ed4=False)
    code, out, _ = _run(capsys, str(b), str(c), "--fail-on", gate)
    assert code == 1 and "one side" in out
    # both null: nothing to compare, nothing crossed
    assert _run(capsys, str(a), str(a), "--fail-on", gate)[0] == 0


def test_thresholds_parse_and_apply():
    t = Threshold.parse("p99_upper_ms:+5%")
    assert (t.column, t.limit, t.relative, t.direction) == ("p99_upper_ms", 5.0, True, 1)
    assert t.crossed(Change(100.0, 105.1)) and not t.crossed(Change(100.0, 105.0))
    assert not t.crossed(Change(100.0, 50.0))
    assert t.crossed(Change(0.0, 1.0)) and not t.crossed(Change(0.0, 0.0))
    absolute = Threshold.parse("bits_p99:2000")  # bits, either direction
    assert absolute.crossed(Change(1e6, 1e6 - 2001)) and not absolute.crossed(
        Change(1e6, 1e6 + 2000)
    )
    assert Change(2.0, 3.0).to_dict() == {"a": 2.0, "b": 3.0, "change": 1.0, "relative": 0.5}
    assert Change(0.0, 3.0).relative is None and Change(0.0, 0.0).relative == 0.0


@pytest.mark.parametrize(
    ("spec", "needle"),
    [
        ("p99:+5%", "p99 is not a compared profile column"),
        ("p99_upper_ms", "expected COLUMN:+N%"),
        ("p99_upper_ms:+x%", "expected COLUMN:+N%"),
        ("p99_upper_ms:+5.5.5%", "'5.5.5' is not a number"),
        ("p99_upper_ms:+1e999%", "must be finite"),
        ("stage_id:+5%", "stage_id is not a compared profile column"),
    ],
)
def test_bad_thresholds_are_one_line(spec, needle, measured, capsys):
    code, out, err = _run(capsys, str(measured), str(measured), "--fail-on", spec)
    assert code == 2 and out == ""
    assert (
        err.count("\n") == 1 and err.startswith("turbo-profile: error: --fail-on") and needle in err
    )
    with pytest.raises(CompareError):
        Threshold.parse(spec)


def test_bad_profiles_are_one_line(measured, tmp_path, capsys):
    missing = tmp_path / "missing.parquet"
    code, _, err = _run(capsys, str(measured), str(missing))
    assert code == 2 and err == f"turbo-profile: error: {missing}: no such profile file\n"
    junk = tmp_path / "junk.parquet"
    junk.write_bytes(b"PAR1 not really")
    code, _, err = _run(capsys, str(junk), str(measured))
    assert code == 2 and err.count("\n") == 1 and str(junk) in err
    code, _, err = _run(capsys, str(measured))
    assert code == 2 and err.startswith("turbo-profile: error:")


@pytest.mark.parametrize("bad", [math.nan, math.inf, -1.0])
def test_a_crafted_bound_is_refused_not_compared(tmp_path, capsys, bad):
    """A NaN bound would cross no threshold and print as invalid JSON: the reader refuses it."""
    good = _synthetic(tmp_path / "good.parquet", 31.0)
    crafted = _synthetic(tmp_path / "crafted.parquet", bad)
    code, out, err = _run(capsys, str(good), str(crafted), "--fail-on", "p99_upper_ms:+5%")
    assert (code, out) == (2, "")
    assert err == f"turbo-profile: error: {crafted}: stage infer/ed4: p99_upper_ms is {bad!r}\n"


def test_compare_api_reads_stored_profiles_only(measured):
    """The importable API: rows for every stage and configuration side, B against A."""
    profile = read_profile(measured)
    result = compare(profile, profile, [Threshold.parse("p50_ms:+1%")])
    assert result.crossings == []
    assert {r.key for r in result.stages} == set(profile.stages)
    assert {(r.key, r.side) for r in result.configurations} == {
        (f"{c['service']}/{c['config']}", ref["side"])
        for c in profile.configurations
        for ref in c["stages"]
    }
