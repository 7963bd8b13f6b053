"""Rows from profiles, accuracy resolution and the compiled curves."""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pyarrow as pa
import pytest
from helpers import ReferenceTables

from curves.compile import Settings, compile_rows, resolve, rtt_grid
from curves.errors import CurvesInputError
from curves.profiles import config_rows_from_profiles
from curves.utility import AffineWeight
from formats.profile import SAMPLE_SCHEMA, STAGE_SCHEMA, read_profile, write_profile
from formats.tables import AccuracyRow, ConfigRow, import_turbo_csv

REFERENCE = Path(__file__).resolve().parents[1] / "artifacts" / "reference"

# --- synthetic profiles -------------------------------------------------------------------


def timed(stage_id: str, op: str, p50: float, p99: float, upper: float | None) -> dict[str, Any]:
    times = {
        "mean": p50,
        "std": 0.1,
        "min": p50 / 2,
        "p50": p50,
        "p90": p99,
        "p99": p99,
        "max": p99 * 2,
        "p99_upper": upper,
    }
    return {
        "stage_id": stage_id,
        "op": op,
        "params": "{}",
        "device": "cpu",
        "requested": 500,
        "n": 500,
        "warmup": 5,
        **{f"{k}_ms": v for k, v in times.items()},
        "enough_for_p99": True,
        "noisy": False,
        "interfered": False,
        "n_effective": 500,
        "distinct_frames": 500,
        "content_dependent": op in ("encode", "decode"),
    }


def payload(stage_id: str, codec: str, bits_p99: float) -> dict[str, Any]:
    bits = {
        "mean": bits_p99 * 0.9,
        "p50": bits_p99 * 0.9,
        "p99": bits_p99,
        "max": bits_p99 * 1.1,
        "p99_upper": bits_p99 * 1.05,
    }
    return {
        "stage_id": stage_id,
        "op": "payload",
        "params": f'{{"codec": "{codec}"}}',
        "requested": 500,
        "n": 500,
        "warmup": 0,
        **{f"bits_{k}": v for k, v in bits.items()},
        "enough_for_p99": True,
        "n_effective": 500,
        "distinct_frames": 500,
    }


JPEG = "payload/jpeg90/input1024@front"
CONFIGURATIONS = [
    {
        "service": "front",
        "config": "ed1-vehicle",
        "model": "ed1",
        "side": "vehicle",
        "task": "detection",
        "placement": None,
        "codec": None,
        "payload": None,
        "stages": [
            {"stage_id": "preprocess/s640@front", "side": "vehicle"},
            {"stage_id": "infer/ed1", "side": "vehicle"},
        ],
    },
    {
        "service": "front",
        "config": "ed4-input-jpeg90",
        "model": "ed4",
        "side": "cloud",
        "task": "detection",
        "placement": "input",
        "codec": "jpeg90",
        "payload": JPEG,
        "stages": [
            {"stage_id": "preprocess/s1024@front", "side": "vehicle"},
            {"stage_id": "encode/jpeg90/input1024@front", "side": "vehicle"},
            {"stage_id": "decode/jpeg90/input1024@front", "side": "cloud"},
            {"stage_id": "infer/ed4", "side": "cloud"},
        ],
    },
]
VEHICLE_ROWS = [
    timed("preprocess/s640@front", "preprocess", 10.0, 12.0, 13.0),
    timed("infer/ed1", "infer", 100.0, 120.0, 125.0),
    timed("preprocess/s1024@front", "preprocess", 20.0, 25.0, 26.0),
    timed("encode/jpeg90/input1024@front", "encode", 5.0, 6.0, None),
    payload(JPEG, "jpeg90", 1.63e6),
]
CLOUD_ROWS = [
    timed("decode/jpeg90/input1024@front", "decode", 3.0, 4.0, 4.5),
    timed("infer/ed4", "infer", 25.0, 30.0, 31.0),
]


def write_synthetic(
    path: Path,
    role: str,
    rows: Sequence[dict[str, Any]],
    configs: Sequence[dict[str, Any]],
    **meta: Any,
) -> Path:
    stages = pa.Table.from_pylist(list(rows), schema=STAGE_SCHEMA)
    write_profile(
        path,
        stages,
        SAMPLE_SCHEMA.empty_table(),
        {"role": role, "configurations": list(configs), **meta},
    )
    return path


@pytest.fixture
def profiles(tmp_path: Path) -> tuple[Path, Path]:
    return (
        write_synthetic(tmp_path / "vehicle.parquet", "vehicle", VEHICLE_ROWS, CONFIGURATIONS),
        write_synthetic(tmp_path / "cloud.parquet", "cloud", CLOUD_ROWS, CONFIGURATIONS),
    )


def test_t_exec_sums_stages_by_side(profiles: tuple[Path, Path]) -> None:
    vehicle, cloud = (read_profile(p) for p in profiles)
    result = config_rows_from_profiles(vehicle, cloud, "p99")
    assert result.missing == ()
    rows = {r.config: r for r in result.table.rows}
    jpeg = rows["ed4-input-jpeg90"]
    assert (jpeg.t_vehicle_ms, jpeg.t_cloud_ms, jpeg.t_exec_ms) == (31.0, 34.0, 65.0)
    assert (jpeg.size_bits, jpeg.lossless, jpeg.service) == (1.63e6, False, "front")
    on_vehicle = rows["ed1-vehicle"]
    assert (on_vehicle.t_exec_ms, on_vehicle.t_cloud_ms, on_vehicle.size_bits) == (132.0, 0.0, 0.0)
    p50 = {r.config: r for r in config_rows_from_profiles(vehicle, cloud, "p50").table.rows}
    assert p50["ed4-input-jpeg90"].t_exec_ms == 20.0 + 5.0 + 3.0 + 25.0


def test_missing_stages_are_named(tmp_path: Path, profiles: tuple[Path, Path]) -> None:
    vehicle = read_profile(profiles[0])
    cloud = read_profile(
        write_synthetic(tmp_path / "c2.parquet", "cloud", CLOUD_ROWS[:1], CONFIGURATIONS)
    )
    result = config_rows_from_profiles(vehicle, cloud, "p99")
    assert [str(m) for m in result.missing] == [
        "front/ed4-input-jpeg90: missing infer/ed4 (cloud p99_ms)"
    ]
    assert [r.config for r in result.table.rows] == ["ed1-vehicle"]
    # No cloud profile: every cloud-side stage is missing. A null p99_upper (too few samples
    # for the bound) is not missing but weak: max_ms stands in, and the row says so.
    upper = config_rows_from_profiles(vehicle, None, "p99_upper")
    assert [str(m) for m in upper.missing] == [
        "front/ed4-input-jpeg90: missing decode/jpeg90/input1024@front (cloud p99_upper_ms), "
        "infer/ed4 (cloud p99_upper_ms)"
    ]


def test_profile_roles(tmp_path: Path, profiles: tuple[Path, Path]) -> None:
    vehicle = read_profile(profiles[0])
    with pytest.raises(CurvesInputError, match="cannot serve the cloud side"):
        config_rows_from_profiles(vehicle, vehicle)
    both = read_profile(
        write_synthetic(tmp_path / "all.parquet", "all", VEHICLE_ROWS + CLOUD_ROWS, CONFIGURATIONS)
    )
    assert len(config_rows_from_profiles(both, None).table.rows) == 2


def test_a_profile_entry_without_task_is_refused(tmp_path: Path) -> None:
    configs = [{k: v for k, v in c.items() if k != "task"} for c in CONFIGURATIONS]
    path = write_synthetic(tmp_path / "all.parquet", "all", VEHICLE_ROWS + CLOUD_ROWS, configs)
    with pytest.raises(CurvesInputError, match="names no task"):
        config_rows_from_profiles(read_profile(path), None)


def test_sides_match_by_service_and_config_across_frame_sets(tmp_path: Path) -> None:
    """A cloud profile made on other frames (other stage ids) still serves the cloud side."""

    def renamed(value: Any) -> Any:
        if isinstance(value, str):
            return value.replace("@front", "@waymo")
        if isinstance(value, dict):
            return {k: renamed(v) for k, v in value.items()}
        if isinstance(value, list):
            return [renamed(v) for v in value]
        return value

    vehicle = write_synthetic(tmp_path / "v.parquet", "vehicle", VEHICLE_ROWS, CONFIGURATIONS)
    cloud = write_synthetic(
        tmp_path / "c.parquet", "cloud", renamed(CLOUD_ROWS), renamed(CONFIGURATIONS)
    )
    same = write_synthetic(tmp_path / "c2.parquet", "cloud", CLOUD_ROWS, CONFIGURATIONS)
    got = config_rows_from_profiles(read_profile(vehicle), read_profile(cloud))
    want = config_rows_from_profiles(read_profile(vehicle), read_profile(same))
    assert not got.missing
    assert [(r.config, r.t_exec_ms, r.size_bits) for r in got.table.rows] == [
        (r.config, r.t_exec_ms, r.size_bits) for r in want.table.rows
    ]


# --- accuracy resolution ------------------------------------------------------------------


@pytest.fixture(scope="module")
def authors() -> tuple[ConfigRow, ...]:
    return import_turbo_csv(REFERENCE / "turbo-authors-experiment-model-info.csv").rows


def acc(
    config: str, value: float, source: str = "published", service: str = "front"
) -> AccuracyRow:
    return AccuracyRow(service, config, value, source)


def test_lossless_configurations_inherit_their_model(authors: tuple[ConfigRow, ...]) -> None:
    table = [acc("ed1", 0.40), acc("ed4", 0.49), acc("ed4-input-jpeg90", 0.48, "assumed")]
    result = resolve(authors, table, Settings())
    got = {c.row.config: (c.accuracy, c.accuracy_source) for c in result.configurations}
    assert got == {
        "ed1-vehicle": (0.40, "inherited"),
        "ed4-image-raw": (0.49, "inherited"),
        "ed4-image-png": (0.49, "inherited"),
        "ed4-input-raw": (0.49, "inherited"),
        "ed4-input-png": (0.49, "inherited"),
        "ed4-input-jpeg90": (0.48, "assumed"),
    }
    dropped = {e.config for e in result.excluded}
    assert dropped == {f"ed4-{p}-jpeg{q}" for p in ("image", "input") for q in (95, 90, 75, 50)} - {
        "ed4-input-jpeg90"
    }
    assert "ed4-image-jpeg50 (lossy, no accuracy)" in result.warnings[0]
    with pytest.raises(CurvesInputError, match=r"without an accuracy: .*front/ed4-image-jpeg50"):
        resolve(authors, table, Settings(strict=True))


def test_inheritance_from_a_lossless_sibling(authors: tuple[ConfigRow, ...]) -> None:
    table = [acc("ed1-vehicle", 0.40, "measured"), acc("ed4-image-raw", 0.49, "measured")]
    result = resolve(authors, table, Settings())
    got = {c.row.config: c for c in result.configurations}
    assert got["ed4-input-png"].accuracy == 0.49
    assert got["ed4-input-png"].accuracy_note == "from front/ed4-image-raw (measured)"
    assert got["ed4-image-raw"].accuracy_source == "measured"
    table.append(acc("ed4-input-raw", 0.48, "measured"))
    with pytest.raises(CurvesInputError, match="lossless configurations of ed4 disagree"):
        resolve(authors, table, Settings())


def test_a_service_row_replaces_the_tables_row(authors: tuple[ConfigRow, ...]) -> None:
    """A measured on-vehicle row for one service wins over the published service-less one."""
    published = next(r for r in authors if r.config == "ed1-vehicle")
    measured = dataclasses.replace(
        published, service="front", t_exec_ms=512.0, t_vehicle_ms=512.0, source="profile"
    )
    table = [acc("ed1", 0.40), acc("ed1", 0.40, service="side_left")]
    result = resolve([*authors, measured], table, Settings())
    got = {(c.service, c.row.config): c.row for c in result.configurations}
    assert got["front", "ed1-vehicle"].t_exec_ms == 512.0
    assert got["side_left", "ed1-vehicle"] == published


@pytest.mark.parametrize(
    ("table", "settings", "match"),
    [
        ([acc("ed4", 0.49)], Settings(), "no on-vehicle configuration"),
        ([acc("ed1", 0.4)], Settings(weights={"rear": AffineWeight()}), "unknown service rear"),
        ([acc("ed1", 0.4)], Settings(slo_ms={"motion": 250.0}), "no SLO for task detection"),
        ([acc("ed1", 0.4)], Settings(statistic="p50"), "not at statistic p50"),
        ([acc("ed1", 0.4), acc("x", 0.3, service="rear")], Settings(strict=True), "service rear"),
    ],
)
def test_resolution_refusals(
    authors: tuple[ConfigRow, ...], table: list[AccuracyRow], settings: Settings, match: str
) -> None:
    with pytest.raises(CurvesInputError, match=match):
        resolve(authors, table, settings)


def test_a_service_without_rows_is_left_out_with_a_warning(authors: tuple[ConfigRow, ...]) -> None:
    result = resolve(authors, [acc("ed1", 0.4), acc("x", 0.3, service="rear")], Settings())
    assert [s.name for s in result.services] == ["front"]
    assert any("service rear" in w for w in result.warnings)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"slo_ms": {"detection": 0.0}}, "SLO of detection must be positive"),
        ({"slo_ms": {"detection": -5.0}}, "SLO of detection must be positive"),
        ({"rtt_ms": ()}, "RTT grid is empty"),
        ({"rtt_ms": (-1.0, 0.0)}, "non-negative"),
        ({"rtt_ms": (5.0, 1.0)}, "strictly increasing"),
    ],
)
def test_settings_refusals(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(CurvesInputError, match=match):
        Settings(**kwargs)


def test_rtt_grid() -> None:
    assert rtt_grid(0, 200, 1) == tuple(float(i) for i in range(201))
    assert rtt_grid(0, 0.3, 0.1) == (0.0, 0.1, 0.2, 0.3)
    with pytest.raises(CurvesInputError, match="empty"):
        rtt_grid(5, 1, 1)
    with pytest.raises(CurvesInputError, match="step must be positive"):
        rtt_grid(0, 1, 0)


# --- compiled curves ----------------------------------------------------------------------


def test_compiled_steps_match_hand_computed_b_c(authors: tuple[ConfigRow, ...]) -> None:
    table = [acc("ed1", 0.40), acc("ed4", 0.49)]
    settings = Settings(rtt_ms=(20.0, 100.0, 150.0), weights={"front": AffineWeight(2.0, 0.1)})
    compilation = compile_rows(authors, table, settings)
    at_20, at_100, at_150 = (curves[0] for curves in compilation.curves)
    steps = {s.config: s for s in at_20.steps}
    # 25.17 Mb / (0.150 - 0.020 - 0.055) s = 335.6 Mbps; the raw image (694.7 Mbps) is dominated
    assert steps["ed4-input-raw"].bandwidth_mbps == pytest.approx(25.17 / 0.075, rel=1e-12)
    assert steps["ed4-input-raw"].utility == pytest.approx(2.0 * 0.49 + 0.1)
    assert dict(at_20.dropped)["ed4-image-raw"] == "dominated by ed4-input-raw"
    # At 100 ms only the raw image, the fastest, still fits: 58.98 Mb / 4.9 ms
    assert [s.config for s in at_100.steps] == ["ed1-vehicle", "ed4-image-raw"]
    assert at_100.steps[1].bandwidth_bps == pytest.approx(58.98e6 / 0.0049)
    # At the SLO itself only the on-vehicle configuration is feasible: not an error
    assert [s.config for s in at_150.steps] == ["ed1-vehicle"]
    assert set(dict(at_150.dropped).values()) == {"infeasible at this RTT"}
    assert all(math.isclose(f.utility[0], 2.0 * 0.40 + 0.1) for f in compilation.frontiers)


def test_on_vehicle_configurations_follow_the_slo(authors: tuple[ConfigRow, ...]) -> None:
    """A more accurate on-vehicle model slower than the SLO is dropped while a faster one meets
    it (no warning); when none meets it the fastest is the floor, and only that is warned
    about (the same rule as curves.utility.vehicle_floor)."""
    authors = tuple(r for r in authors if r.lossless)  # every configuration has an accuracy
    ed1 = next(r for r in authors if r.config == "ed1-vehicle")  # 135.6 ms
    ed3 = dataclasses.replace(
        ed1, config="ed3-vehicle", model="ed3", t_exec_ms=180.0, t_vehicle_ms=180.0, source="t"
    )
    table = [acc("ed1", 0.40), acc("ed3", 0.45), acc("ed4", 0.49)]
    meets = compile_rows([*authors, ed3], table, Settings(rtt_ms=(0.0, 20.0)))
    assert not any("slower than their SLO" in w for w in meets.resolution.warnings)
    for (curve,) in meets.curves:
        assert curve.steps[0].config == "ed1-vehicle"
        assert dict(curve.dropped)["ed3-vehicle"] == "misses the SLO on the vehicle"
    resolve([*authors, ed3], table, Settings(strict=True))  # nothing to refuse

    tight = Settings(slo_ms={"detection": 100.0}, rtt_ms=(0.0, 20.0))
    slow = compile_rows([*authors, ed3], table, tight)
    assert [w for w in slow.resolution.warnings if "slower than their SLO" in w] == [
        "on-vehicle configurations slower than their SLO: front/ed1-vehicle (135.6 ms > "
        "detection SLO 100 ms); kept as the floor, since the on-vehicle model always runs, "
        "and it earns 0 (late results are worth nothing)"
    ]
    assert [(f.service, f.config) for f in slow.resolution.late] == [("front", "ed1-vehicle")]
    for (curve,) in slow.curves:
        assert curve.steps[0].config == "ed1-vehicle"
        assert (curve.steps[0].utility, curve.steps[0].accuracy) == (0.0, 0.0)
        assert dict(curve.dropped)["ed3-vehicle"] == "misses the SLO on the vehicle"
    with pytest.raises(CurvesInputError, match=r"front/ed1-vehicle \(135.6 ms"):
        resolve([*authors, ed3], table, dataclasses.replace(tight, strict=True))


def test_build_from_profiles(
    tmp_path: Path, profiles: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    from curves.bundle import Bundle
    from curves.cli import main

    accuracy = tmp_path / "acc.csv"
    accuracy.write_text(
        "service,config,accuracy,source\nfront,ed1,0.40,published\n"
        "front,ed4-input-jpeg90,0.48,assumed\n"
    )
    out = tmp_path / "b.zip"
    argv = [
        "build",
        "--vehicle-profile",
        str(profiles[0]),
        "--accuracy",
        str(accuracy),
        "--rtt",
        "0:50:10",
        "--statistic",
        "p99",
        "-o",
        str(out),
    ]
    assert main([*argv, "--strict"]) == 2 and not out.exists()
    err = capsys.readouterr().err
    assert "stages missing: front/ed4-input-jpeg90: the profiles lack decode/jpeg90" in err
    assert main([*argv, "--cloud-profile", str(profiles[1])]) == 0
    bundle = Bundle.load(out)
    bundle.verify()
    row = bundle.configurations.to_pylist()[1]
    assert (row["config"], row["t_vehicle_ms"], row["t_cloud_ms"]) == (
        "ed4-input-jpeg90",
        31.0,
        34.0,
    )
    roles = [i["role"] for i in bundle.manifest["inputs"]]
    assert roles == ["vehicle-profile", "cloud-profile", "accuracy-table"]
    # 1.63 Mb / (0.150 - 0.065 - 0.020) s
    step = bundle.curves(20)[0].steps[1]
    assert step.bandwidth_bps == pytest.approx(1.63e6 / 0.065)


def _build_argv(tmp_path: Path, *extra: str) -> list[str]:
    accuracy = tmp_path / "acc.csv"
    accuracy.write_text(
        "service,config,accuracy,source\nfront,ed1,0.40,published\n"
        "front,ed4-input-jpeg90,0.48,assumed\n"
    )
    # The synthetic profiles have a null p99_upper: build at the point estimate.
    return ["build", "--accuracy", str(accuracy), "--rtt", "0:50:10", "--statistic", "p99", *extra]


def test_the_manifest_records_every_build_warning(
    tmp_path: Path, profiles: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    """The profiles' "left out" warnings are recorded too, as printed."""
    from curves.bundle import Bundle
    from curves.cli import main

    out = tmp_path / "b.zip"
    assert (
        main([*_build_argv(tmp_path, "--vehicle-profile", str(profiles[0])), "-o", str(out)]) == 0
    )
    printed = [
        line.removeprefix("turbo-curves: warning: ")
        for line in capsys.readouterr().err.splitlines()
    ]
    warnings = Bundle.load(out).manifest["warnings"]
    assert warnings == printed
    assert warnings[0].startswith(
        "left out front/ed4-input-jpeg90: the profiles lack decode/jpeg90/input1024@front"
    )
    # the vehicle stages and payload of the configuration left out are measured, not used
    unused = Bundle.load(out).manifest["unused_rows"]
    assert {u["stage"] for u in unused} == {
        "preprocess/s1024@front",
        "encode/jpeg90/input1024@front",
        JPEG,
    }
    assert all(u["why"].startswith("its configuration is left out") for u in unused)
    assert all(u["configurations"] == ["front/ed4-input-jpeg90"] for u in unused)
    assert any("3 measured rows no configuration of the bundle uses" in w for w in warnings)


def test_a_slow_on_vehicle_configuration_stays_the_floor_with_a_warning(
    tmp_path: Path, profiles: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    from curves.bundle import Bundle
    from curves.cli import main

    sides = ("--vehicle-profile", str(profiles[0]), "--cloud-profile", str(profiles[1]))
    argv = _build_argv(tmp_path, *sides, "--slo", "detection=100ms")
    out = tmp_path / "b.zip"
    assert main([*argv, "--strict", "-o", str(out)]) == 2 and not out.exists()
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert "on-vehicle configurations slower than their SLO: front/ed1-vehicle (132 ms > " in err
    assert main([*argv, "-o", str(out)]) == 0
    bundle = Bundle.load(out)
    assert [w for w in bundle.manifest["warnings"] if "front/ed1-vehicle (132 ms" in w] == [
        "on-vehicle configurations slower than their SLO: front/ed1-vehicle (132 ms > detection "
        "SLO 100 ms); kept as the floor, since the on-vehicle model always runs, and it earns 0 "
        "(late results are worth nothing)"
    ]
    sentence = (
        "front: the on-vehicle model ed1-vehicle takes 132 ms, missing its 100 ms SLO on the "
        "machine it was profiled on, so it earns nothing and only cloud configurations that "
        "answer in time add accuracy"
    )
    assert f"turbo-curves: note: {sentence}" in capsys.readouterr().err
    assert bundle.manifest["late_fallback"] == "zero"
    assert bundle.manifest["late_on_vehicle"] == [
        {"service": "front", "config": "ed1-vehicle", "t_exec_ms": 132.0, "slo_ms": 100.0}
    ]
    assert all(curve.steps[0].config == "ed1-vehicle" for curve in bundle.curves(0))
    assert all(curve.steps[0].utility == 0.0 for curve in bundle.curves(0))
    bundle.verify()
    assert main(["show", str(out), "--rtt", "0"]) == 0
    assert sentence in capsys.readouterr().out
    assert main([*argv, "--late-fallback", "keep", "-o", str(out)]) == 0
    kept = Bundle.load(out)
    kept.verify()
    assert kept.manifest["late_fallback"] == "keep"
    assert all(curve.steps[0].utility > 0.0 for curve in kept.curves(0))
    assert "yet counts as on time (--late-fallback keep)" in kept.late_floor_sentences()[0]


def test_a_configuration_given_by_a_profile_and_a_service_row_is_refused(
    tmp_path: Path, profiles: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    from curves.cli import main
    from formats.tables import ConfigTable, write_config_table

    authors_csv = REFERENCE / "turbo-authors-experiment-model-info.csv"
    published = next(r for r in import_turbo_csv(authors_csv).rows if r.side == "vehicle")
    table = tmp_path / "front.parquet"
    write_config_table(table, ConfigTable((dataclasses.replace(published, service="front"),)))
    sides = ("--vehicle-profile", str(profiles[0]), "--cloud-profile", str(profiles[1]))
    out = tmp_path / "out" / "b.zip"
    argv = _build_argv(tmp_path, "--config-table", str(table), *sides, "-o", str(out))
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and not (tmp_path / "out").exists()
    assert f"front/ed1-vehicle: given by two inputs ({table}, profiles {profiles[0]}" in err


def test_a_profile_row_replaces_the_service_less_table_row(
    tmp_path: Path, profiles: tuple[Path, Path]
) -> None:
    """Not a duplicate: the measured front/ed1-vehicle replaces the published ed1-vehicle."""
    from curves.bundle import Bundle
    from curves.cli import main

    sides = ("--vehicle-profile", str(profiles[0]), "--cloud-profile", str(profiles[1]))
    out = tmp_path / "b.zip"
    authors = REFERENCE / "turbo-authors-configs.parquet"
    assert main(_build_argv(tmp_path, "--config-table", str(authors), *sides, "-o", str(out))) == 0
    rows = {r["config"]: r for r in Bundle.load(out).configurations.to_pylist()}
    assert rows["ed1-vehicle"]["t_exec_ms"] == 132.0
    assert rows["ed1-vehicle"]["source"].startswith("profiles:")


def test_equal_jpeg_penalties_leave_only_ed6_image_jpeg_steps(
    reference_tables: ReferenceTables,
) -> None:
    """artifacts/reference/README.md: at the same model and quality the input-JPEG twin is as
    accurate and smaller; it is also faster for ED2 and ED4, so their image-JPEG
    configurations are never steps. ED6's image runtimes are shorter: a step at 30-39 ms."""
    rows, accuracies = reference_tables
    front = [a for a in accuracies if a.service == "front"]
    compilation = compile_rows(rows, front, Settings())
    steps: dict[str, list[float]] = {}
    for rtt, (curve,) in zip(compilation.settings.rtt_ms, compilation.curves, strict=True):
        for step in curve.steps:
            if "-image-jpeg" in step.config:
                steps.setdefault(step.config, []).append(rtt)
    assert steps == {
        "ed6-image-jpeg75": [30.0, 31.0, 32.0, 33.0, 34.0],
        "ed6-image-jpeg95": [35.0, 36.0, 37.0, 38.0, 39.0],
    }


def test_the_default_rtt_grid_ends_at_the_largest_slo() -> None:
    """Between 200 and ~204 ms a motion cloud configuration still meets its 250 ms SLO: the
    default grid covers every SLO; an explicit grid is kept as given."""
    from curves.compile import default_rtt_grid

    assert Settings().rtt_ms == tuple(float(i) for i in range(251))
    assert default_rtt_grid({"detection": 150.5})[-2:] == (150.0, 150.5)
    assert Settings(rtt_ms=(0.0, 20.0)).rtt_ms == (0.0, 20.0)
    assert Settings(slo_ms={"detection": 100.0}).rtt_ms[-1] == 100.0
    with pytest.raises(CurvesInputError, match="late fallback"):
        Settings(late_fallback="sometimes")


def test_the_issue_13_allocation_under_the_papers_rule(reference_tables: ReferenceTables) -> None:
    """This CPU's ED1 at 413.8 ms against 150 ms: B0 reads 0.037 (not 0.371); at 50 Mbps / 20
    ms the old rule claimed 0.435 for an allocation worth 0.368 under the paper's rule, whose
    best is 0.431."""
    from curves.allocate import allocate

    rows, accuracy = reference_tables
    late = [
        dataclasses.replace(r, t_exec_ms=413.8, t_vehicle_ms=413.8)
        if r.config == "ed1-vehicle"
        else r
        for r in rows
    ]

    def mean(choices: Sequence[Any]) -> float:
        return sum(c.accuracy for c in choices) / len(choices)

    paper = compile_rows(late, accuracy, Settings(rtt_ms=(20.0,)))
    kept = compile_rows(late, accuracy, Settings(rtt_ms=(20.0,), late_fallback="keep"))
    assert mean([c.steps[0] for c in paper.curves[0]]) == pytest.approx(0.0369, abs=1e-4)
    old = allocate(kept.curves[0], 50e6, 0.02, frontier=kept.frontiers[0])
    new = allocate(paper.curves[0], 50e6, 0.02, frontier=paper.frontiers[0])
    assert mean(old.services) == pytest.approx(0.4348, abs=1e-4)
    assert mean(new.services) == pytest.approx(0.4306, abs=1e-4)
    steps = {(c.service, s.config): s for c in paper.curves[0] for s in c.steps}
    worth = [steps[c.service, c.config].accuracy for c in old.services]
    assert sum(worth) / len(worth) == pytest.approx(0.3679, abs=1e-4)


# --- rows that cannot support the P99 ------------------------------------------------------


def _weak_profiles(tmp_path: Path) -> tuple[Path, Path]:
    """The synthetic profiles with a quick look's rows: 30 samples (no p99_upper), a noisy
    and an interfered stage, payload sizes from 4 built-in stand-in frames."""
    vehicle = [dict(r) for r in VEHICLE_ROWS]
    for r in vehicle:
        if r["op"] == "payload":
            r.update(n=4, requested=4, enough_for_p99=False, source="builtin-1920x1280")
        else:
            r.update(n=30, enough_for_p99=False, p99_upper_ms=None)
    vehicle[0]["noisy"] = True
    cloud = [{**r, "interfered": r["op"] == "infer"} for r in CLOUD_ROWS]
    frames = {"sources": [{"name": "builtin-1920x1280", "origin": "builtin", "stand_in": True}]}
    return (
        write_synthetic(tmp_path / "v.parquet", "vehicle", vehicle, CONFIGURATIONS, frames=frames),
        write_synthetic(tmp_path / "c.parquet", "cloud", cloud, CONFIGURATIONS),
    )


def test_weak_rows_are_refused_unless_allowed_and_then_recorded(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from curves.bundle import Bundle
    from curves.cli import main

    vehicle, cloud = _weak_profiles(tmp_path)
    out = tmp_path / "b.zip"
    argv = [*_build_argv(tmp_path)[:-2], "--vehicle-profile", str(vehicle)]
    argv += ["--cloud-profile", str(cloud), "-o", str(out)]
    assert main(argv) == 2 and not out.exists()  # the default statistic is p99_upper
    err = capsys.readouterr().err
    assert "cannot support the P99 of p99_upper" in err and "--allow-weak" in err
    assert main([*argv, "--allow-weak"]) == 0
    bundle = Bundle.load(out)
    bundle.verify()
    assert bundle.manifest["statistic"] == "p99_upper"
    weak = bundle.manifest["weak_rows"]
    whys = {(w["config"], w["stage"], w["why"]) for w in weak}
    assert (
        "ed1-vehicle",
        "preprocess/s640@front",
        "n=30 samples, too few for a P99 at 99% confidence (459)",
    ) in whys
    assert (
        "ed1-vehicle",
        "preprocess/s640@front",
        "noisy (IQR above the profile's noise threshold of the median)",
    ) in whys
    assert any(s == "infer/ed4" and w.startswith("interfered") for _, s, w in whys)
    assert any(s == JPEG and "n=4 frames" in w for _, s, w in whys)
    assert any("max_ms used" in w for _, _, w in whys)
    # max_ms stands in for the missing bound: 2 x p99 in the synthetic rows.
    ed1 = next(r for r in bundle.configurations.to_pylist() if r["config"] == "ed1-vehicle")
    assert ed1["t_exec_ms"] == pytest.approx(12.0 * 2 + 120.0 * 2)
    sources = bundle.configurations.column("source").to_pylist()
    assert any("built-in stand-in frames" in s for s in sources)
    capsys.readouterr()
    assert main(["verify", str(out)]) == 0
    assert f"{len(weak)} weak rows, built with --allow-weak" in capsys.readouterr().out
    assert main(["show", str(out), "--rtt", "20"]) == 0
    shown = capsys.readouterr().out
    assert f"weak rows (built with --allow-weak): {len(weak)}" in shown
    assert "note: payloads of 1 configurations from built-in stand-in frames" in shown


def test_a_weak_row_naming_no_configuration_fails_verify(tmp_path: Path) -> None:
    from curves.bundle import Bundle
    from curves.errors import BundleError
    from curves.verify import verify

    vehicle, cloud = _weak_profiles(tmp_path)
    out = tmp_path / "b.zip"
    argv = [*_build_argv(tmp_path)[:-2], "--vehicle-profile", str(vehicle)]
    from curves.cli import main

    assert main([*argv, "--cloud-profile", str(cloud), "--allow-weak", "-o", str(out)]) == 0
    bundle = Bundle.load(out)
    bundle.manifest["weak_rows"].append(
        {"service": "rear", "config": "x", "stage": "s", "why": "w"}
    )
    with pytest.raises(BundleError, match="names no configuration"):
        verify(bundle)


# --- one statistic, tables beside profiles, unused rows ------------------------------------


def test_the_default_statistic_takes_upper_bounds_of_times_and_sizes(
    profiles: tuple[Path, Path],
) -> None:
    vehicle, cloud = (read_profile(p) for p in profiles)
    rows = config_rows_from_profiles(vehicle, cloud)
    cloud_row = next(r for r in rows.table.rows if r.config == "ed4-input-jpeg90")
    assert cloud_row.statistic == "p99_upper"
    assert cloud_row.size_bits == pytest.approx(1.63e6 * 1.05)  # bits_p99_upper
    # encode has no bound in the synthetic rows: its max stands in, and says so
    assert cloud_row.t_vehicle_ms == pytest.approx(26.0 + 12.0)
    assert cloud_row.t_cloud_ms == pytest.approx(4.5 + 31.0)
    assert "payload bits_p99_upper" in cloud_row.source
    assert any("max_ms used" in w.why for w in rows.weak)
    assert {k for k in rows.used} == {("front", "ed1-vehicle"), ("front", "ed4-input-jpeg90")}
    assert (str(profiles[0]), JPEG) in rows.used["front", "ed4-input-jpeg90"]


def _table(path: Path, statistic: str = "p99") -> Path:
    from formats.tables import ConfigTable, write_config_table

    rows = (
        ConfigRow("detection", "ed4-input-jpeg90", "ed4", "cloud", 1.5e6, 60.0, statistic,
                  placement="input", codec="jpeg90", source="published: table"),
        ConfigRow("detection", "ed4-input-raw", "ed4", "cloud", 25e6, 58.0, statistic,
                  placement="input", codec="raw", source="published: table"),
    )  # fmt: skip
    write_config_table(path, ConfigTable(rows))
    return path


def test_a_profile_and_a_published_table_build_on_the_first_try(
    tmp_path: Path, profiles: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    """A vehicle profile (its cloud configuration has no cloud side) with a published table of
    point P99s, at the default statistic: the table's rows keep their statistic, recorded and
    said; the profile's rows no configuration uses are named with why; the summary counts
    what was left out as the warnings do."""
    from curves.bundle import Bundle
    from curves.cli import main

    accuracy = tmp_path / "acc.csv"
    accuracy.write_text(
        "service,config,accuracy,source\nfront,ed1,0.40,published\n"
        "front,ed4-input-jpeg90,0.48,assumed\nfront,ed4-input-raw,0.5,assumed\n"
    )
    table = _table(tmp_path / "t.parquet")
    out = tmp_path / "b.zip"
    argv = ["build", "--vehicle-profile", str(profiles[0]), "--config-table", str(table)]
    argv += ["--accuracy", str(accuracy), "--rtt", "0:50:10", "--allow-weak", "-o", str(out)]
    assert main(argv) == 0
    captured = capsys.readouterr()
    bundle = Bundle.load(out)
    bundle.verify()
    manifest = bundle.manifest
    assert manifest["statistic"] == "p99_upper"
    assert manifest["table_statistics"] == [
        {"input": str(table), "statistic": "p99", "configurations": 2}
    ]
    stats = {r["config"]: r["statistic"] for r in bundle.configurations.to_pylist()}
    assert stats == {"ed1-vehicle": "p99_upper", "ed4-input-jpeg90": "p99", "ed4-input-raw": "p99"}
    assert "2 configuration rows at statistic p99" in captured.err
    unused = {u["stage"]: u["why"] for u in manifest["unused_rows"]}
    assert set(unused) == {"preprocess/s1024@front", "encode/jpeg90/input1024@front", JPEG}
    assert all("cannot be split into the sides" in why for why in unused.values())
    assert "3 measured rows no configuration of the bundle uses" in captured.err
    assert "3 configurations (0 left out)" in captured.out
    # verify holds the table rows to the recorded statistics
    from bundle_files import rewrite

    from curves.errors import BundleError

    def drop(members: dict[str, bytes]) -> None:
        members["manifest.json"] = json.dumps({**manifest, "table_statistics": []}).encode()

    tampered = rewrite(out, tmp_path / "t.zip", drop)
    with pytest.raises(BundleError, match="statistic p99, the manifest's is p99_upper"):
        Bundle.load(tampered).verify()


def test_a_table_at_another_statistic_alone_or_the_wrong_way_is_refused(
    tmp_path: Path, profiles: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    from curves.cli import main

    argv = _build_argv(tmp_path, "--config-table", str(_table(tmp_path / "t.parquet", "p50")))
    argv += ["--vehicle-profile", str(profiles[0]), "-o", str(tmp_path / "b.zip")]
    argv[argv.index("--statistic") + 1] = "p99_upper"
    assert main([*argv, "--allow-weak"]) == 2  # p50 beside P99 upper bounds: refused
    assert "rows at statistic p50, the build's is p99_upper" in capsys.readouterr().err


def test_left_out_configurations_are_counted_as_the_warnings_say(
    tmp_path: Path, profiles: tuple[Path, Path], capsys: pytest.CaptureFixture[str]
) -> None:
    from curves.bundle import Bundle
    from curves.cli import main

    out = tmp_path / "b.zip"
    assert (
        main([*_build_argv(tmp_path, "--vehicle-profile", str(profiles[0])), "-o", str(out)]) == 0
    )
    captured = capsys.readouterr()
    assert captured.err.count("left out front/") == 1
    assert "1 configurations (1 left out)" in captured.out
    excluded = Bundle.load(out).manifest["excluded"]
    assert [(e["config"], e["reason"]) for e in excluded] == [
        (
            "ed4-input-jpeg90",
            "the profiles lack decode/jpeg90/input1024@front (cloud p99_ms), infer/ed4 "
            "(cloud p99_ms)",
        )
    ]


def test_the_weakness_rules_of_a_row() -> None:
    from formats.profile import weakness

    row = {**timed("encode/png/image@s", "encode", 5.0, 6.0, 7.0), "source": "s"}
    assert weakness(row, "p99_upper", min_samples=459) == []
    (why,) = weakness(row, "p99_upper", min_samples=459, stand_ins={"s"})
    assert why == "content-dependent times over built-in stand-in frames, not driving frames"
    few = {**row, "distinct_frames": 4}
    assert weakness(few, "p99", min_samples=459) == [
        "content-dependent times over 4 distinct frames, fewer than the 459 a P99 over frames needs"
    ]
    assert weakness({**few, "content_dependent": False}, "p99", min_samples=459) == []
    older = {**row, "content_dependent": None, "distinct_frames": None}  # a 1.3.0 encode row
    assert "over not recorded distinct frames" in weakness(older, "p99", min_samples=459)[0]
    clustered = {**row, "enough_for_p99": False, "n_effective": 300, "p99_upper_ms": None}
    whys = weakness(clustered, "p99_upper", min_samples=459)
    assert whys[0] == (
        "n=500 samples (n_effective 300: the largest ones cluster), too few for a P99 at 99% "
        "confidence (459)"
    )
    assert whys[-1] == "p99_upper_ms is null (too few effective samples): max_ms used"
    assert weakness(few, "p50", min_samples=459) == []  # a median needs no 459 frames
    assert weakness({**few, "noisy": True}, "p50", min_samples=459)[0].startswith("noisy")
