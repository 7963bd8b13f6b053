"""Dynamic-utility policies (paper section 5.1.1) on a hand-made per-frame table.

One service, an on-vehicle model (0.2 everywhere) and two cloud configurations, two scenes
of four moments. Global means: a 0.30, b 0.55. Scene s0: a and b both 0.5 (a, the cheaper,
wins ties); scene s1: b. With bandwidth for both, each policy picks as worked out below.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from bundle_files import rewrite

from curves import Bundle
from curves.build import write_bundle
from curves.cli import main as curves_main
from curves.compile import Settings, compile_rows
from curves.errors import BundleError, CurvesInputError
from curves.windows import curves_with_accuracies
from evaluator import dynamic
from evaluator.cli import main
from evaluator.results import PERFRAME_KIND, PERFRAME_SCHEMA
from evaluator.storage import write_parquet
from formats.header import header
from formats.metadata import with_metadata
from formats.tables import (
    AccuracyRow,
    ConfigRow,
    ConfigTable,
    write_accuracy_csv,
    write_config_table,
)
from formats.windows import WINDOWS_SCHEMA

ACC = {
    "veh": [0.2] * 8,
    "a": [0.9, 0.9, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1],
    "b": [0.5] * 4 + [0.6] * 4,
}
EXPECTED = {  # %pt over on-vehicle-only, per moment
    "global": [30, 30, 30, 30, 40, 40, 40, 40],  # b everywhere
    "scenario": [70, 70, -10, -10, 40, 40, 40, 40],  # a in s0, b in s1
    "window2": [70, 70, 30, 30, 40, 40, 40, 40],  # s0: a (from t0), then b (from t2)
    "window4": [70, 70, -10, -10, 40, 40, 40, 40],  # one window per scene, from its first moment
    "oracle": [70, 70, 30, 30, 40, 40, 40, 40],
}


def _table(acc: Mapping[str, list[float]] = ACC) -> pa.Table:
    rows = [
        {
            "service": "front",
            "config": config,
            "image_id": t + 1,
            "segment": f"s{t // 4}",
            "timestamp": t,
            "label": str(t),
            "width": 8,
            "height": 8,
            "accuracy": value,
            "n_truth": 1,
            "n_detections": 1,
            "evaluated_as": config,
        }
        for config, values in acc.items()
        for t, value in enumerate(values)
    ]
    return pa.Table.from_pylist(rows, schema=PERFRAME_SCHEMA)


def _pick(estimates: Mapping[tuple[str, str], float], budget_bps: float) -> Mapping[str, str]:
    """Enough bandwidth for both cloud configurations: the best estimate, a on ties."""
    if budget_bps == 0:
        return {"front": "veh"}
    return {"front": "a" if estimates["front", "a"] >= estimates["front", "b"] else "b"}


@pytest.mark.parametrize("policy", sorted(EXPECTED))
def test_policies_known_answers(policy: str) -> None:
    gains = dynamic.improvements(dynamic.moments(_table()), policy, _pick, 1e9)
    assert gains.tolist() == pytest.approx(EXPECTED[policy])


def test_policy_order_and_oracle_is_window_one() -> None:
    assert dynamic.policies() == (
        "global",
        "scenario",
        "window50",
        "window30",
        "window20",
        "window10",
        "oracle",
    )
    m = dynamic.moments(_table())
    assert dynamic.policy_estimates(m, "oracle")[1].tolist() == (
        dynamic.policy_estimates(m, "window1")[1].tolist()
    )


def test_frame_without_truth_falls_back_to_global_and_is_not_scored() -> None:
    acc = {k: list(v) for k, v in ACC.items()}
    for values in acc.values():
        values[0] = float("nan")  # moment 0 has no ground truth
    gains = dynamic.improvements(dynamic.moments(_table(acc)), "window2", _pick, 1e9)
    assert np.isnan(gains[0])
    # Window s0/0 estimates from moment 0: NaN -> global (a 0.2, b 4.1/7), so b at moment 1.
    assert gains[1] == pytest.approx(30.0)
    summary = dynamic.summarize("window2", gains)
    assert summary.moments == 7 and summary.percentiles["p50"] == pytest.approx(40.0)


def _rows() -> list[ConfigRow]:
    return [
        ConfigRow(
            task="detection",
            config="veh",
            model="m1",
            side="vehicle",
            size_bits=0.0,
            t_exec_ms=50.0,
            statistic="p99",
            source="test",
        ),
        *(
            ConfigRow(
                task="detection",
                config=config,
                model="m2",
                side="cloud",
                size_bits=bits,
                t_exec_ms=50.0,
                statistic="p99",
                placement="input",
                codec=codec,
                source="test",
            )
            for config, bits, codec in (("a", 1e6, "jpeg90"), ("b", 5e6, "jpeg50"))
        ),
    ]


ACCURACIES = [
    AccuracyRow("front", c, v, "assumed") for c, v in (("veh", 0.2), ("a", 0.3), ("b", 0.5))
]


def _bundle(path: Path) -> Path:
    write_bundle(path, compile_rows(_rows(), ACCURACIES, Settings()), [])
    return path


def test_cli_allocates_with_the_bundle_and_plots(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    perframe = tmp_path / "acc.frames.parquet"
    write_parquet(perframe, _table(), PERFRAME_KIND, {})
    bundle = _bundle(tmp_path / "b.curves.zip")
    fig = tmp_path / "fig10.png"
    args = ["dynamic", str(perframe), "--bundle", str(bundle), "--rtt", "20", "--windows", "2,4"]
    assert main([*args, "--bandwidth", "100", "-o", str(fig)]) == 0
    report = {p["policy"]: p for p in json.loads(capsys.readouterr().out)["policies"]}
    assert list(report) == ["global", "scenario", "window4", "window2", "oracle"]
    for policy, result in report.items():
        assert result["mean"] == pytest.approx(np.mean(EXPECTED[policy]))
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # 20 Mbps buys a (12.5 Mbps at 20 ms RTT) but not b (62.5): the oracle runs a where it
    # beats the on-vehicle model (moments 0 and 1) and stays on the vehicle elsewhere.
    assert main([*args, "--bandwidth", "20"]) == 0
    report = {p["policy"]: p for p in json.loads(capsys.readouterr().out)["policies"]}
    assert report["oracle"]["mean"] == pytest.approx(np.mean([70, 70, 0, 0, 0, 0, 0, 0]))


def test_cli_refuses_a_table_without_the_bundle_configurations(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    perframe = tmp_path / "p.parquet"
    write_parquet(perframe, _table({"veh": ACC["veh"], "a": ACC["a"]}), PERFRAME_KIND, {})
    bundle = _bundle(tmp_path / "b.curves.zip")
    code = main(
        [
            "dynamic",
            str(perframe),
            "--bundle",
            str(bundle),
            "--rtt",
            "20",
            "--bandwidth",
            "100",
            "-o",
            str(tmp_path / "f.png"),
        ]
    )
    assert code == 2 and not (tmp_path / "f.png").exists()
    assert "no rows for front/b" in capsys.readouterr().err


def _windowed_bundle(tmp_path: Path, acc: Mapping[str, list[float]] = ACC) -> tuple[Path, Path]:
    """`turbo-eval windows` (4 moments per window: one per scene) into `turbo-curves build`."""
    perframe = tmp_path / "acc.frames.parquet"
    write_parquet(perframe, _table(acc), PERFRAME_KIND, {"dataset": {"kind": "coco"}})
    windows = tmp_path / "windows.parquet"
    assert main(["windows", str(perframe), "--window", "4", "-o", str(windows)]) == 0
    bundle = tmp_path / "w.curves.zip"
    args = _build_args(tmp_path)
    assert curves_main([*args, "--window-accuracy", str(windows), "-o", str(bundle)]) == 0
    return windows, bundle


def _build_args(tmp_path: Path) -> list[str]:
    """`turbo-curves build` of the configurations and static accuracies above."""
    table = tmp_path / "configs.parquet"
    write_config_table(table, ConfigTable(tuple(_rows()), {}))
    accuracy = tmp_path / "acc.csv"
    write_accuracy_csv(accuracy, ACCURACIES)
    return ["build", "--config-table", str(table), "--accuracy", str(accuracy)]


def test_windowed_accuracies_reach_the_bundle_and_the_allocator(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    windows, path = _windowed_bundle(tmp_path)
    rows = pq.read_table(windows).to_pylist()
    # Window k's accuracies are those of its first moment: s0 from t0, s1 from t4.
    assert {(r["window"], r["segment"], r["start"], r["config"], r["accuracy"]) for r in rows} == {
        (0, "s0", 0, "veh", 0.2),
        (0, "s0", 0, "a", 0.9),
        (0, "s0", 0, "b", 0.5),
        (1, "s1", 0, "veh", 0.2),
        (1, "s1", 0, "a", 0.1),
        (1, "s1", 0, "b", 0.6),
    }
    bundle = Bundle.load(path)
    bundle.verify()
    assert bundle.manifest["schema_version"] == "1.3.0"
    assert bundle.manifest["windows"] == {"size": 4, "count": 2, "policy": "window4"}
    assert "window-accuracy" in {i["role"] for i in bundle.manifest["inputs"]}
    assert bundle.window_count == 2
    chosen = {
        window: bundle.allocate(100, 20, window=window).services[0].config
        for window in (None, 0, 1)
    }
    assert chosen == {None: "b", 0: "a", 1: "b"}  # base: b 0.5 > a 0.3; window 0: a 0.9
    assert bundle.allocate(100, 20, window=0).services[0].accuracy == 0.9
    assert bundle.window_curves(0, 20) is bundle.window_curves(0, 20)  # computed once
    with pytest.raises(CurvesInputError, match="window 2 is not in the bundle"):
        bundle.allocate(100, 20, window=2)
    assert Bundle.load(_bundle(tmp_path / "plain.curves.zip")).window_count == 0


def test_window_curves_without_overrides_are_the_stored_curves(reference_bundle: Bundle) -> None:
    settings, resolution = reference_bundle.resolution()
    for rtt in reference_bundle.rtt_grid_ms[:3]:
        assert curves_with_accuracies(settings, resolution, {}, rtt) == reference_bundle.curves(rtt)


def test_window_rows_of_unknown_configurations_are_left_out_with_a_warning(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _, path = _windowed_bundle(tmp_path, {**ACC, "c": [0.4] * 8})
    assert "left out window accuracies of 1 configurations" in capsys.readouterr().err
    table = Bundle.load(path).window_table
    assert table is not None and "c" not in table.column("config").to_pylist()


def test_bad_window_table_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.parquet"
    rows = [{"window": 0, "segment": "s", "start": 0, "service": "front", "config": "a"}]
    table = pa.Table.from_pylist([{**rows[0], "accuracy": 1.5}], schema=WINDOWS_SCHEMA)
    pq.write_table(with_metadata(table, header("window-accuracy", "1.0.0")), bad)
    out = tmp_path / "b.curves.zip"
    args = _build_args(tmp_path)
    assert curves_main([*args, "--window-accuracy", str(bad), "-o", str(out)]) == 2
    assert "accuracies must be numbers in [0, 1]" in capsys.readouterr().err
    assert not out.exists()


def test_bundle_with_a_bad_windows_member_does_not_load(tmp_path: Path) -> None:
    """A windows member edited with its digest updated: the member's own checks refuse it."""
    _, path = _windowed_bundle(tmp_path)

    def change(members: dict[str, bytes]) -> None:
        table = pq.read_table(pa.BufferReader(members["windows.parquet"]))
        table = table.set_column(5, "accuracy", pa.array([2.0] * table.num_rows))
        sink = pa.BufferOutputStream()
        pq.write_table(table, sink)
        blob = sink.getvalue().to_pybytes()
        members["windows.parquet"] = blob
        manifest = json.loads(members["manifest.json"])
        entry = manifest["members"]["windows.parquet"]
        entry.update(sha256=hashlib.sha256(blob).hexdigest(), bytes=len(blob))
        members["manifest.json"] = json.dumps(manifest).encode()

    with pytest.raises(BundleError, match=r"windows.parquet: accuracies must be numbers"):
        Bundle.load(rewrite(path, tmp_path / "bad.curves.zip", change))
