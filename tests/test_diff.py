"""`turbo-curves diff`: what changed between two bundles, its JSON, text and exit codes."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from helpers import ReferenceTables, run

from curves.build import write_bundle
from curves.bundle import Bundle
from curves.compile import Settings, compile_rows
from curves.diff import diff, format_diff, leaf_changes, spans
from formats.bundle import InputFile
from formats.tables import AccuracyRow, ConfigRow

GRID = tuple(float(r) for r in range(0, 101, 10))


def _bundle(
    path: Path,
    rows: Sequence[ConfigRow],
    accuracies: Sequence[AccuracyRow],
    settings: Settings | None = None,
    inputs: Sequence[InputFile] = (),
) -> Path:
    compilation = compile_rows(rows, accuracies, settings or Settings(rtt_ms=GRID))
    write_bundle(path, compilation, inputs)
    return path


def _slower(rows: Sequence[ConfigRow], model: str, factor: float) -> tuple[ConfigRow, ...]:
    """The rows with `model`'s execution times `factor` times longer."""
    return tuple(
        replace(r, t_exec_ms=r.t_exec_ms * factor) if r.model == model else r for r in rows
    )


def _json(capsys: pytest.CaptureFixture[str], a: Path, b: Path) -> tuple[int, dict[str, Any]]:
    """`diff A B --json`: the exit code and the parsed differences."""
    code, out, _ = run(capsys, "diff", str(a), str(b), "--json")
    return code, json.loads(out)


@pytest.fixture(scope="module")
def bundles(
    reference_tables: ReferenceTables, tmp_path_factory: pytest.TempPathFactory
) -> dict[str, Path]:
    """The reference tables as a bundle (`a`), rebuilt from the same tables recording an
    input (`same`: other provenance), with
    ED4 10% slower (`slow`), and without the motion service (`cameras`)."""
    rows, accuracies = reference_tables
    folder = tmp_path_factory.mktemp("diff")
    return {
        "a": _bundle(folder / "a.zip", rows, accuracies),
        "same": _bundle(
            folder / "same.zip", rows, accuracies, inputs=[InputFile("accuracy-table", "x", "0")]
        ),
        "slow": _bundle(folder / "slow.zip", _slower(rows, "ed4", 1.1), accuracies),
        "cameras": _bundle(
            folder / "cameras.zip", rows, [a for a in accuracies if a.service != "motion"]
        ),
    }


def test_a_bundle_against_itself_is_identical_and_exits_0(
    bundles: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    code, found = _json(capsys, bundles["a"], bundles["a"])
    assert code == 0
    assert found["identical"] and not found["differs"]
    assert found["settings"] == found["provenance"] == found["steps"] == []
    assert found["allocations"] == []
    assert found["rtt_ms"] == list(GRID)
    assert len(found["bandwidth_mbps"]) == 201  # 0:1000:5, the default
    code, out, _ = run(capsys, "diff", str(bundles["a"]), str(bundles["a"]))
    assert code == 0 and "identical (the same bundle ID)" in out


def test_a_rebuild_from_the_same_inputs_has_the_same_curves(
    bundles: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    a, same = Bundle.load(bundles["a"]), Bundle.load(bundles["same"])
    found = diff(a, same, bandwidths_mbps=(0.0, 50.0, 500.0))
    assert not found.identical and not found.differs  # provenance alone is no difference
    assert found.settings == ()
    assert [c.key for c in found.provenance] == ["inputs"]
    code, out, _ = run(capsys, "diff", str(bundles["a"]), str(bundles["same"]))
    assert code == 0
    assert "provenance:\n  inputs: [] -> [{" in out
    assert out.strip().endswith("the curves are the same")


def test_a_slower_model_moves_its_steps_and_changes_allocations(
    bundles: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    code, found = _json(capsys, bundles["a"], bundles["slow"])
    assert code == 1 and found["differs"] and not found["identical"]
    assert found["settings"] == []  # the same settings: only the inputs changed
    changed = found["configurations"]["changed"]
    assert changed and {c["field"] for c in changed} == {"t_exec_ms"}
    assert {c["config"].split("-")[0] for c in changed} == {"ed4"}
    jpeg90 = next(
        c for c in changed if c["service"] == "front" and c["config"] == "ed4-input-jpeg90"
    )
    assert (jpeg90["a"], jpeg90["b"]) == (70.5, pytest.approx(77.55))
    moved = [(s["rtt_ms"], s["service"], m) for s in found["steps"] for m in s["moved"]]
    assert moved and all(m["config"].startswith("ed4-") for _, _, m in moved)
    # b_c = S / (t_SLO - t_exec - t_RTT): ED4 input JPEG q90 (1.63 Mb, 70.5 ms) at RTT 20 ms
    step = next(
        m
        for rtt, service, m in moved
        if (rtt, service) == (20.0, "front") and m["config"] == "ed4-input-jpeg90"
    )
    assert step["a"]["bandwidth_mbps"] == pytest.approx(1.63 / (0.150 - 0.0705 - 0.020))
    assert step["b"]["bandwidth_mbps"] == pytest.approx(1.63 / (0.150 - 0.07755 - 0.020))
    assert all(m["b"]["bandwidth_mbps"] > m["a"]["bandwidth_mbps"] for _, _, m in moved)
    # Slower ED4 leaves the SLO at a lower RTT: some of its steps are lost
    lost = {m["config"] for s in found["steps"] for m in s["lost"]}
    assert any(c.startswith("ed4-") for c in lost)
    a, b = Bundle.load(bundles["a"]), Bundle.load(bundles["slow"])
    assert found["allocations"]
    for change in found["allocations"][:20]:  # each as the two bundles allocate
        rtt, bandwidth = change["rtt_ms"], change["bandwidth_mbps"]
        chosen_a = {c.service: c.config for c in a.allocate(bandwidth, rtt).services}
        chosen_b = {c.service: c.config for c in b.allocate(bandwidth, rtt).services}
        for s in change["services"]:
            assert (chosen_a[s["service"]], chosen_b[s["service"]]) == (s["a"], s["b"])
        assert change["a"]["utility"] == a.allocate(bandwidth, rtt).utility


def test_the_text_form_groups_services_and_rtts(
    bundles: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, _ = run(
        capsys,
        "diff",
        str(bundles["a"]),
        str(bundles["slow"]),
        "--rtt",
        "20,30",
        "--bandwidth",
        "0:200:50",
    )
    assert code == 1
    cameras = "front, front_left, front_right, side_left, side_right"
    assert f"{cameras} ed4-input-jpeg90: moved at 20-30 ms (b_c +" in out
    assert "configurations: 0 only in A, 0 only in B, " in out
    assert "allocations: " in out and "of 10 (RTT, bandwidth) points differ" in out
    assert out.strip().endswith("the curves differ")


def test_services_and_configurations_only_one_bundle_has(
    bundles: dict[str, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    code, found = _json(capsys, bundles["a"], bundles["cameras"])
    assert code == 1
    assert found["services"] == {"only_a": ["motion"], "only_b": []}
    assert {c["service"] for c in found["configurations"]["only_a"]} == {"motion"}
    assert any(c["key"] == "services" for c in found["settings"])
    # allocations compare the services both have, and each side's own mean accuracy
    assert all(s["service"] != "motion" for c in found["allocations"] for s in c["services"])


def test_settings_are_listed_by_leaf(
    reference_tables: ReferenceTables, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rows, accuracies = reference_tables
    settings = Settings(rtt_ms=GRID, slo_ms={"detection": 160.0, "motion": 250.0})
    b = _bundle(tmp_path / "slo.zip", rows, accuracies, settings)
    a = _bundle(tmp_path / "a.zip", rows, accuracies)
    code, out, _ = run(capsys, "diff", str(a), str(b), "--rtt", "20", "--bandwidth", "100")
    assert code == 1
    assert "  slo_ms.detection: 150.0 -> 160.0" in out
    assert "  services.front.slo_ms: 150.0 -> 160.0" in out


def test_spans_and_leaves() -> None:
    assert spans([0.0, 10.0, 20.0, 40.0, 50.0], [0, 1, 2, 4], "ms") == "0-20, 50 ms"
    assert spans([5.0], [0], "Mbps") == "5 Mbps"
    assert leaf_changes("x", {"a": 1, "b": [1.0]}, {"a": 1, "b": [2.0]}) == ["x.b: [1.0] -> [2.0]"]
    services = [{"name": "front", "slo_ms": 150.0}, {"name": "motion", "slo_ms": 250.0}]
    moved = [{"name": "front", "slo_ms": 150.0}, {"name": "motion", "slo_ms": 200.0}]
    assert leaf_changes("services", services, moved) == ["services.motion.slo_ms: 250.0 -> 200.0"]
    grid = [float(r) for r in range(10)]
    assert leaf_changes("rtt_ms", grid, grid[:5]) == [
        "rtt_ms: 0..9 (10 values) -> [0.0, 1.0, 2.0, 3.0, 4.0]"
    ]


def test_the_curves_of_identical_bundles_format_as_the_same(bundles: dict[str, Path]) -> None:
    a = Bundle.load(bundles["a"])
    lines = format_diff(diff(a, Bundle.load(bundles["same"]), (20.0,), (100.0,)))
    assert "steps at 1 RTTs (20 ms): unchanged" in lines
    assert "allocations at 1 (RTT, bandwidth) points: unchanged" in lines


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--rtt", "500"], "outside the bundle's grid"),
        (["--rtt", "abc"], "--rtt: 'abc' is not a duration"),
        (["--bandwidth", "-5"], "--bandwidth '-5' is negative"),
    ],
)
def test_bad_options_are_one_line_and_exit_2(
    bundles: dict[str, Path], capsys: pytest.CaptureFixture[str], argv: list[str], message: str
) -> None:
    code, out, err = run(capsys, "diff", str(bundles["a"]), str(bundles["slow"]), *argv)
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and message in err


def test_a_bundle_that_is_not_one_is_refused(
    bundles: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.zip"
    bad.write_bytes(bundles["a"].read_bytes()[:1000])
    code, out, err = run(capsys, "diff", str(bundles["a"]), str(bad))
    assert code == 2 and out == "" and err.count("\n") == 1
    code, _, err = run(capsys, "diff", str(bundles["a"]), str(tmp_path / "missing.zip"))
    assert code == 2 and err.count("\n") == 1
