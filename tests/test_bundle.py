"""Bundle round trip, verification of tampered bundles, and allocation from a bundle."""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import tempfile
import warnings
import zipfile
from collections.abc import Callable
from decimal import Decimal
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from bundle_files import rewrite
from helpers import ANY_READING, ReferenceTables, allocate_bruteforce, needs_compile
from hypothesis import given, settings
from hypothesis import strategies as st

from curves import solvers
from curves.build import write_bundle
from curves.bundle import NO_ILP, Bundle
from curves.compile import Compilation, Settings, compile_rows, rtt_grid
from curves.errors import BundleError, CurvesInputError, SolverError
from curves.utility import grid_point
from formats.bundle import MANIFEST_TYPES, InputFile, bundle_id, read_archive
from formats.errors import FormatError
from formats.tables import AccuracyRow, ConfigRow

pytestmark = pytest.mark.vehicle

GRID = rtt_grid(0, 160, 10)


@pytest.fixture(scope="module")
def compilation(reference_tables: ReferenceTables) -> Compilation:
    rows, accuracies = reference_tables
    return compile_rows(rows, accuracies, Settings(rtt_ms=GRID))


@pytest.fixture(scope="module")
def bundle_path(compilation: Compilation, tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("bundle") / "demo.zip"
    write_bundle(path, compilation, [InputFile("accuracy-table", "a.csv", "0" * 64)])
    return path


@pytest.fixture(scope="module")
def bundle(bundle_path: Path) -> Bundle:
    return Bundle.load(bundle_path)


def test_round_trip(compilation: Compilation, bundle: Bundle) -> None:
    assert bundle.services == (
        "front",
        "front_left",
        "front_right",
        "side_left",
        "side_right",
        "motion",
    )
    assert bundle.rtt_grid_ms == GRID
    for rtt, want in zip(GRID, compilation.curves, strict=True):
        assert bundle.curves(rtt) == want
    for rtt, want_f in zip(GRID, compilation.frontiers, strict=True):
        got = bundle.frontier(rtt)
        assert np.array_equal(got.bandwidth_bps, want_f.bandwidth_bps)
        assert np.array_equal(got.utility, want_f.utility)
        assert np.array_equal(got.choice, want_f.choice)
    manifest = bundle.manifest
    assert manifest["schema_version"] == "1.3.0"
    assert {"platform", "python", "libraries"} <= set(manifest["machine"])
    assert manifest["slo_ms"] == {"detection": 150.0, "motion": 250.0}
    assert manifest["inputs"] == [{"role": "accuracy-table", "path": "a.csv", "sha256": "0" * 64}]
    assert set(manifest["members"]) == {
        "configurations.parquet",
        "steps.parquet",
        "dropped.parquet",
        "frontier.parquet",
    }
    assert bundle.configurations.num_rows == 5 * 49 + 2
    ed4 = bundle.configurations.filter(
        pa.compute.equal(bundle.configurations["config"], "ed4-image-png")
    ).to_pylist()[0]
    assert (ed4["accuracy"], ed4["accuracy_source"], ed4["size_bits"]) == (
        0.492,
        "inherited",
        33.82e6,
    )


def test_every_candidate_is_a_step_or_dropped(bundle: Bundle) -> None:
    for rtt in GRID:
        for curve in bundle.curves(rtt):
            n = 49 if curve.service != "motion" else 2
            names = [s.config for s in curve.steps] + [c for c, _ in curve.dropped]
            assert sorted(names) == sorted(set(names)) and len(names) == n


def test_verify_accepts_the_written_bundle(bundle: Bundle) -> None:
    bundle.verify()


@needs_compile
def test_allocate(bundle: Bundle) -> None:
    result = bundle.allocate(bandwidth_mbps=150, rtt_ms=20)
    assert result.fallback is None and result.note is None
    assert result.allocated_bps <= 150e6 * (1 + 1e-9)
    assert result.utility == pytest.approx(sum(c.utility for c in result.services))
    assert bundle.allocate(150, 20, solver="pulp").utility == pytest.approx(result.utility)


def test_allocate_between_and_above_the_grid(bundle: Bundle) -> None:
    between = bundle.allocate(150, 15)
    assert between.note is not None and "20 ms" in between.note
    assert between.utility == bundle.allocate(150, 20).utility
    above = bundle.allocate(150, 161)
    assert above.fallback is not None and "exceeds" in above.fallback
    assert [c.config for c in above.services][:1] == ["ed1-vehicle"]


@pytest.mark.parametrize(
    ("bandwidth", "rtt", "reason"),
    [
        (math.nan, 20, "NaN"),
        (-1, 20, "negative"),
        (math.inf, 20, "infinite"),
        (150, math.nan, "NaN"),
        (150, -3, "negative"),
        (150, math.inf, "infinite"),
        ("fast", 20, "not a number"),
        ("150", 20, "not a number"),  # strings are not numbers in the Python API
        (150, "20", "not a number"),
        (True, 20, "not a number"),
        (150, False, "not a number"),
        (np.array([150.0, 1.0]), 20, "not a number"),
        (np.array([150.0]), 20, "not a number"),
        (Decimal("NaN"), 20, "NaN"),
        (Decimal("sNaN"), 20, "not a number"),
        (150, None, "not a number"),
    ],
)
def test_allocate_never_raises_on_bad_readings(
    bundle: Bundle, bandwidth: object, rtt: object, reason: str
) -> None:
    result = bundle.allocate(bandwidth, rtt)  # type: ignore[arg-type]
    assert result.fallback is not None and reason in result.fallback
    assert all(c.bandwidth_bps == 0.0 for c in result.services)


@pytest.mark.parametrize(
    "reading", [np.float64(150), np.float32(150), np.int64(150), Decimal(150), np.array(150.0)]
)
def test_numbers_of_any_kind_are_readings(bundle: Bundle, reading: object) -> None:
    result = bundle.allocate(reading, np.float64(20))  # type: ignore[arg-type]
    assert result.fallback is None and result.utility == bundle.allocate(150, 20).utility


def test_one_rtt_tolerance_for_the_grid_and_the_allocation(bundle: Bundle) -> None:
    """Found in review: at 200.0000001 ms (top of its grid) Bundle.allocate thought the RTT
    above the grid but answered for the grid point, with neither note nor fallback. One rule
    (curves.utility.grid_point) now decides: within 1e-9 of a grid RTT is that grid RTT."""
    top = bundle.rtt_grid_ms[-1]
    on_top = bundle.allocate(150, top)
    for rtt in (top * (1 + 5e-10), top * (1 - 5e-10), 160.0000001):
        result = bundle.allocate(150, rtt)
        assert (result.note, result.fallback) == (None, None)
        assert result.services is on_top.services
        assert bundle.grid_index(rtt) == len(bundle.rtt_grid_ms) - 1
    above = bundle.allocate(150, top * (1 + 2e-9))
    assert above.fallback is not None and "exceeds" in above.fallback and above.note is None
    assert bundle.grid_index(top * (1 + 2e-9)) == len(bundle.rtt_grid_ms)
    for rtt in (20.00000001, 19.99999999):
        assert (bundle.allocate(150, rtt).note, bundle.allocate(150, rtt).fallback) == (None, None)
    assert bundle.allocate(150, 20.0000001).note is not None  # 5e-9 above: not 20 ms
    between = bundle.allocate(150, 20.001)
    assert between.note == "RTT 20.001 ms is between grid points: used the curves for 30 ms"
    for rtt in np.linspace(0.0, 170.0, 1001).tolist() + [10 * (1 + k * 1e-9) for k in (-2, 2)]:
        i = bundle.grid_index(rtt)
        result = bundle.allocate(150, rtt)
        assert (result.fallback is None) == (i < len(bundle.rtt_grid_ms))
        assert (result.note is None) == (
            i == len(bundle.rtt_grid_ms) or grid_point(bundle.rtt_grid_s, rtt / 1e3)[1]
        )


def test_allocate_reuses_the_bundles_records(bundle: Bundle) -> None:
    """Each grid RTT's frontier points are built once, by Bundle.load, and the fallback uses
    point 0's records."""
    first = bundle.allocate(150, 20)
    assert bundle.allocate(150, 20, "frontier").services is first.services
    assert bundle.allocate(math.nan, 20).services is bundle.allocate(0, 20).services
    assert bundle.allocate("x", 500).services is bundle.allocate(0, 160).services
    assert bundle.frontier(20).rtt_s == 0.02 and bundle.frontier(15).rtt_s == 0.02


def test_curves_outside_the_grid(bundle: Bundle) -> None:
    assert bundle.curves(12.5) == bundle.curves(20)
    for rtt in (-1.0, 170.0):
        with pytest.raises(CurvesInputError, match="outside the bundle's grid"):
            bundle.curves(rtt)


# --- tampering ----------------------------------------------------------------------------


def _manifest_edit(edit: Callable[[dict], None]) -> Callable[[dict[str, bytes]], None]:
    def change(members: dict[str, bytes]) -> None:
        manifest = json.loads(members["manifest.json"])
        edit(manifest)
        members["manifest.json"] = json.dumps(manifest).encode()

    return change


def _steps_edit(members: dict[str, bytes], rehash: bool) -> None:
    steps = pq.read_table(io.BytesIO(members["steps.parquet"]))
    bandwidth = steps["bandwidth_bps"].to_pylist()
    bandwidth[1] *= 0.5  # a cheaper step than the configuration allows
    steps = steps.set_column(4, "bandwidth_bps", pa.array(bandwidth))
    buffer = io.BytesIO()
    pq.write_table(steps, buffer)
    members["steps.parquet"] = buffer.getvalue()
    if rehash:
        manifest = json.loads(members["manifest.json"])
        manifest["members"]["steps.parquet"].update(
            sha256=hashlib.sha256(buffer.getvalue()).hexdigest(), bytes=len(buffer.getvalue())
        )
        members["manifest.json"] = json.dumps(manifest).encode()


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda m: _steps_edit(m, rehash=False), r"more than the \d+ bytes the manifest records"),
        (lambda m: m.update({"steps.parquet": bytes(reversed(m["steps.parquet"]))}), "SHA-256"),
        (_manifest_edit(lambda m: m.update(schema_version="2.0.0")), "unknown major"),
        (_manifest_edit(lambda m: m.update(format="other")), "not a turbo-curves-bundle"),
        (lambda m: m.pop("frontier.parquet"), "do not match the manifest"),
    ],
)
def test_load_refuses_tampered_bundles(
    bundle_path: Path, tmp_path: Path, change: Callable[[dict[str, bytes]], None], match: str
) -> None:
    with pytest.raises(BundleError, match=match):
        Bundle.load(rewrite(bundle_path, tmp_path / "t.zip", change))


@pytest.mark.parametrize(
    ("key", "value"),
    [
        (key, value)
        for key in sorted(MANIFEST_TYPES)
        for value in (None, "x", 1, True, [], {})
        if not isinstance(value, MANIFEST_TYPES[key])
    ],
)
def test_load_refuses_manifest_keys_of_another_type(
    bundle_path: Path, tmp_path: Path, key: str, value: object
) -> None:
    """What `show`, `plot` and `verify` read from the manifest has its documented JSON type, or
    the bundle does not load: a null `weak_rows` is refused, not a TypeError in `verify`."""
    crafted = rewrite(
        bundle_path, tmp_path / "t.zip", _manifest_edit(lambda m: m.update({key: value}))
    )
    with pytest.raises(
        BundleError, match=f"manifest {key} is not (an array|an object|a string|true)"
    ):
        Bundle.load(crafted)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda m: _steps_edit(m, rehash=True), "steps of front at 0 ms differ"),
        (_manifest_edit(lambda m: m["slo_ms"].update(detection=140.0)), "differ"),
        (_manifest_edit(lambda m: m["services"][0]["weight"].update(a=2.0)), "differ"),
    ],
)
def test_verify_recomputes_what_digests_cannot_catch(
    bundle_path: Path, tmp_path: Path, change: Callable[[dict[str, bytes]], None], match: str
) -> None:
    tampered = Bundle.load(rewrite(bundle_path, tmp_path / "t.zip", change))
    with pytest.raises(BundleError, match=match):
        tampered.verify()


def _dropped_reason(table: pa.Table) -> pa.Table:
    reasons = table["reason"].to_pylist()
    reasons[0] = "dominated by nothing"
    return _set(table, "reason", reasons)


def _dropped_reversed_per_group(table: pa.Table) -> pa.Table:
    """The same dropped candidates, each (RTT, service) group's in reverse order."""
    keys = list(zip(table["rtt_ms"].to_pylist(), table["service"].to_pylist(), strict=True))
    order, start = [], 0
    for end in range(1, len(keys) + 1):
        if end == len(keys) or keys[end] != keys[start]:
            order += range(end - 1, start - 1, -1)
            start = end
    return table.take(pa.array(order))


def test_verify_names_a_changed_dropped_reason(bundle_path: Path, tmp_path: Path) -> None:
    change = _table_edit("dropped.parquet", _dropped_reason)
    tampered = Bundle.load(rewrite(bundle_path, tmp_path / "t.zip", change))
    with pytest.raises(BundleError, match="steps of front at 0 ms differ"):
        tampered.verify()


def test_verify_takes_dropped_candidates_in_any_order(bundle_path: Path, tmp_path: Path) -> None:
    """The format leaves the order of a group's dropped candidates open: verify compares them
    as sets once the tables differ row by row."""
    change = _table_edit("dropped.parquet", _dropped_reversed_per_group)
    reordered = Bundle.load(rewrite(bundle_path, tmp_path / "t.zip", change))
    assert (
        reordered.dropped["config"].to_pylist()
        != Bundle.load(bundle_path).dropped["config"].to_pylist()
    )
    reordered.verify()


def test_not_a_bundle(tmp_path: Path) -> None:
    (tmp_path / "x.zip").write_text("hello")
    with pytest.raises(BundleError, match="not a bundle archive"):
        Bundle.load(tmp_path / "x.zip")
    with pytest.raises(BundleError, match="no such bundle"):
        Bundle.load(tmp_path / "missing.zip")


# --- allocation through the bundle API ----------------------------------------------------

SOLVERS = ("frontier", "pulp", "highs")
ALLOCATION_KEYS = {"bandwidth_mbps", "rtt_ms", "solver", "utility", "services"}


def _grid_rtt(bundle: Bundle, rtt_ms: float) -> float | None:
    i = bundle.grid_index(rtt_ms)
    return bundle.rtt_grid_ms[i] if i < len(bundle.rtt_grid_ms) else None


def check_solvers_agree(bundle: Bundle, bandwidth_mbps: float, rtt_ms: float) -> float:
    """The three solvers' allocations through Bundle.allocate; returns their common utility."""
    results = [bundle.allocate(bandwidth_mbps, rtt_ms, solver) for solver in SOLVERS]
    used = _grid_rtt(bundle, rtt_ms)
    on_grid = used is not None and grid_point(bundle.rtt_grid_s, rtt_ms / 1e3)[1]
    for solver, result in zip(SOLVERS, results, strict=True):
        shape = result.to_dict()
        assert ALLOCATION_KEYS <= set(shape) <= ALLOCATION_KEYS | {"note", "fallback"}
        assert shape["solver"] == solver
        assert [s["service"] for s in shape["services"]] == list(bundle.services)  # type: ignore[union-attr]
        assert result.utility == pytest.approx(results[0].utility, abs=1e-9)
        assert result.allocated_bps == pytest.approx(results[0].allocated_bps, rel=1e-9)
        if used is None:
            assert result.fallback is not None and "exceeds" in result.fallback
            continue
        assert result.fallback is None
        assert result.allocated_bps <= bandwidth_mbps * 1e6 * (1 + 1e-9)
        assert (result.note is None) == on_grid
    return results[0].utility


@needs_compile
@settings(max_examples=30, deadline=None)
@given(
    bandwidth=st.floats(0, 3000, allow_nan=False),
    rtt=st.one_of(st.floats(0, 170, allow_nan=False), st.sampled_from(GRID)),
)
def test_solvers_agree_on_the_reference_bundle(
    bundle: Bundle, bandwidth: float, rtt: float
) -> None:
    check_solvers_agree(bundle, bandwidth, rtt)


def _small_bundle(
    directory: Path, services: list[list[tuple[float, float, float]]], grid: tuple[float, ...]
) -> Bundle:
    """A bundle of detection services s0, s1, ... with one vehicle and some cloud configs each
    (megabits, ms, accuracy)."""
    rows = []
    accuracies = [AccuracyRow(f"s{k}", "veh", 0.3, "assumed") for k in range(len(services))]
    for k, configs in enumerate(services):
        rows.append(
            ConfigRow(
                "detection", "veh", "m0", "vehicle", 0.0, 100.0, "p99", f"s{k}", source="test"
            )
        )
        for i, (size_mb, t_exec_ms, accuracy) in enumerate(configs):
            config = f"c{i}"
            rows.append(
                ConfigRow(
                    "detection",
                    config,
                    f"m{i + 1}",
                    "cloud",
                    size_mb * 1e6,
                    t_exec_ms,
                    "p99",
                    f"s{k}",
                    source="test",
                )
            )
            accuracies.append(AccuracyRow(f"s{k}", config, accuracy, "assumed"))
    path = directory / "small.curves.zip"
    write_bundle(path, compile_rows(rows, accuracies, Settings(rtt_ms=grid)), [])
    return Bundle.load(path)


_CONFIG = st.tuples(
    st.floats(0.01, 50.0), st.floats(1.0, 140.0), st.floats(0.0, 1.0).map(lambda a: round(a, 3))
)


@needs_compile
@settings(max_examples=25, deadline=None)
@given(
    services=st.lists(st.lists(_CONFIG, max_size=4), min_size=1, max_size=3),
    bandwidth=st.floats(0, 2000, allow_nan=False),
    rtt=st.floats(0, 120, allow_nan=False),
)
def test_random_bundles_all_solvers_and_brute_force_agree(
    services: list[list[tuple[float, float, float]]], bandwidth: float, rtt: float
) -> None:
    with tempfile.TemporaryDirectory() as directory:
        small = _small_bundle(Path(directory), services, (0.0, 25.0, 50.0, 100.0))
    utility = check_solvers_agree(small, bandwidth, rtt)
    used = _grid_rtt(small, rtt)
    if used is not None:
        brute = allocate_bruteforce(small.curves(used), bandwidth * 1e6)
        assert utility == pytest.approx(brute.utility, abs=1e-9)


@settings(max_examples=100, deadline=None)
@given(bandwidth=ANY_READING, rtt=ANY_READING)
def test_allocate_answers_any_reading(bundle: Bundle, bandwidth: object, rtt: object) -> None:
    """The vehicle API never raises on a reading, whatever it is (curves.allocate.as_float
    decides what is a number: the same rule as allocate's)."""
    result = bundle.allocate(bandwidth, rtt)  # type: ignore[arg-type]
    json.dumps(result.to_dict(), allow_nan=False)
    assert len(result.services) == len(bundle.services)
    if isinstance(bandwidth, (bool, np.bool_, str, bytes)):
        assert result.fallback == "bandwidth is not a number"
    if isinstance(rtt, (bool, np.bool_, str, bytes)):
        assert result.fallback is not None
    if result.fallback is not None:
        assert all(c.bandwidth_bps == 0.0 for c in result.services)
    else:
        assert result.allocated_bps <= float(bandwidth) * 1e6 * (1 + 1e-9)  # type: ignore[arg-type]


def test_accuracy_provenance_comes_from_the_bundle(bundle: Bundle) -> None:
    text = bundle.accuracy_provenance()
    assert text.startswith("Accuracies of 247 configurations: ")
    assert "assumed" in text and "inherited" in text and "published" in text
    assert "a stand-in, not the paper's Waymo accuracy" in text


def test_resolution_round_trips(compilation: Compilation, bundle: Bundle) -> None:
    settings_, resolution = bundle.resolution()
    assert settings_.rtt_ms == GRID
    assert resolution.services == compilation.resolution.services
    # Shared rows (service None in the table) are stored per service.
    want = compilation.resolution.configurations
    assert [dataclasses.replace(c.row, service=c.service) for c in want] == [
        c.row for c in resolution.configurations
    ]
    assert [(c.accuracy, c.accuracy_source, c.accuracy_note) for c in want] == [
        (c.accuracy, c.accuracy_source, c.accuracy_note) for c in resolution.configurations
    ]


# --- tampering that digests cannot catch, and malformed members ---------------------------


def _table_edit(
    member: str, edit: Callable[[pa.Table], pa.Table]
) -> Callable[[dict[str, bytes]], None]:
    """Rewrite one Parquet member and record its new digest and row count in the manifest."""

    def change(members: dict[str, bytes]) -> None:
        table = edit(pq.read_table(io.BytesIO(members[member])))
        buffer = io.BytesIO()
        pq.write_table(table, buffer)
        members[member] = buffer.getvalue()
        manifest = json.loads(members["manifest.json"])
        manifest["members"][member].update(
            sha256=hashlib.sha256(buffer.getvalue()).hexdigest(),
            bytes=len(buffer.getvalue()),
            rows=table.num_rows,
        )
        members["manifest.json"] = json.dumps(manifest).encode()

    return change


def _set(table: pa.Table, column: str, values: list[object]) -> pa.Table:
    index = table.schema.get_field_index(column)
    return table.set_column(index, table.schema.field(index), pa.array(values, table[column].type))


def _strings(table: pa.Table, column: str) -> pa.Table:
    """`column` holding text where numbers belong."""
    index = table.schema.get_field_index(column)
    return table.set_column(index, column, pa.array(["high"] * table.num_rows))


def _steps_accuracy(table: pa.Table) -> pa.Table:
    accuracy = table["accuracy"].to_pylist()
    accuracy[1] -= 0.1  # the step's configuration is no less accurate than before
    return _set(table, "accuracy", accuracy)


def _frontier_off_grid(table: pa.Table) -> pa.Table:
    at_0 = sum(1 for r in table["rtt_ms"].to_pylist() if r == 0.0)
    rtt = table["rtt_ms"].to_pylist()
    rtt[at_0 - 1] = 5.0  # the last point at 0 ms, moved between the grid's 0 and 10 ms
    return _set(table, "rtt_ms", rtt)


def _frontier_renumbered(table: pa.Table) -> pa.Table:
    return _set(table, "point", [p + 1 for p in table["point"].to_pylist()])


def _frontier_dearer(table: pa.Table) -> pa.Table:
    """Point 1 at 0 ms a little dearer than its steps (still increasing)."""
    bandwidth = table["bandwidth_bps"].to_pylist()
    bandwidth[1] *= 1 + 1e-6
    return _set(table, "bandwidth_bps", bandwidth)


def _frontier_noise(table: pa.Table) -> pa.Table:
    """Point 1 at 0 ms only rounding noise above point 0."""
    utility = table["utility"].to_pylist()
    utility[1] = utility[0] + 1e-15
    return _set(table, "utility", utility)


def _configs(edit: Callable[[dict], dict]) -> Callable[[dict[str, bytes]], None]:
    """Edit configuration rows (dicts); the schema stays that of the member."""

    def table_edit(table: pa.Table) -> pa.Table:
        return pa.Table.from_pylist([edit(dict(r)) for r in table.to_pylist()], table.schema)

    return _table_edit("configurations.parquet", table_edit)


def _extra_service(table: pa.Table) -> pa.Table:
    rows = table.to_pylist()
    rows += [r | {"service": "rear"} for r in rows if r["service"] == "motion"]
    return pa.Table.from_pylist(rows, table.schema)


def _front(config: str, **changes: object) -> Callable[[dict], dict]:
    def edit(row: dict) -> dict:
        return row | changes if (row["service"], row["config"]) == ("front", config) else row

    return edit


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (_table_edit("steps.parquet", _steps_accuracy), "steps of front at 0 ms differ"),
        (
            _configs(_front("ed4-input-jpeg90", accuracy_source="guessed")),
            "accuracy_source 'guessed' is not one of",
        ),
        (_configs(_front("ed4-image-png", statistic="p50")), "statistic p50, the manifest's"),
        (
            _table_edit("configurations.parquet", _extra_service),
            "service rear is not in the manifest",
        ),
        # ED4 on the PNG image (284 ms) is never feasible: no curve shows its accuracy.
        (
            _configs(_front("ed4-image-png", accuracy=0.3)),
            "inherited accuracy 0.3 is not that of front/ed4",
        ),
        (
            _configs(_front("ed4-image-png", accuracy_note="from front/ed2 (published)")),
            "inherited accuracy 0.492 is not that of front/ed2",
        ),
    ],
)
def test_verify_checks_what_the_curves_do_not_show(
    bundle_path: Path, tmp_path: Path, change: Callable[[dict[str, bytes]], None], match: str
) -> None:
    tampered = Bundle.load(rewrite(bundle_path, tmp_path / "t.zip", change))
    with pytest.raises(BundleError, match=match):
        tampered.verify()


def _garbage(members: dict[str, bytes]) -> None:
    members["dropped.parquet"] = b"not parquet at all"
    manifest = json.loads(members["manifest.json"])
    manifest["members"]["dropped.parquet"]["sha256"] = hashlib.sha256(
        b"not parquet at all"
    ).hexdigest()
    members["manifest.json"] = json.dumps(manifest).encode()


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (_garbage, "dropped.parquet is not a readable Parquet table"),
        (
            _manifest_edit(lambda m: m["members"].update({"steps.parquet": "deadbeef"})),
            "manifest members is not an object of member objects",
        ),
        (_manifest_edit(lambda m: m.update(members=["steps.parquet"])), "manifest members is not"),
        (
            _manifest_edit(lambda m: m["members"]["steps.parquet"].update(rows=3)),
            r"steps.parquet has \d+ rows, the manifest records 3",
        ),
        (
            _table_edit("frontier.parquet", _frontier_off_grid),
            "frontier rows at an RTT that is not on the grid",
        ),
        (
            _table_edit("frontier.parquet", _frontier_renumbered),
            "frontier points at 0 ms are not numbered 0, 1",
        ),
        (
            _table_edit("frontier.parquet", _frontier_dearer),
            "frontier at 0 ms: frontier bandwidth is not the sum of the steps it chooses",
        ),
        (
            _table_edit("frontier.parquet", _frontier_noise),
            "frontier utility must increase by more than the tolerance",
        ),
        (
            _table_edit("steps.parquet", lambda t: _strings(t, "accuracy")),
            "steps.parquet column accuracy is string, not double",
        ),
        (_manifest_edit(lambda m: m.update(slo_ms=[150.0])), "manifest slo_ms is not an object"),
    ],
)
def test_load_refuses_malformed_bundles(
    bundle_path: Path, tmp_path: Path, change: Callable[[dict[str, bytes]], None], match: str
) -> None:
    """Past the digests, malformed content is a BundleError (one line), never a traceback."""
    with pytest.raises(BundleError, match=match):
        Bundle.load(rewrite(bundle_path, tmp_path / "t.zip", change)).verify()


def _extra_member(schema_version: str) -> Callable[[dict[str, bytes]], None]:
    def change(members: dict[str, bytes]) -> None:
        members["extra.json"] = b"{}"
        manifest = json.loads(members["manifest.json"])
        manifest["schema_version"] = schema_version
        manifest["members"]["extra.json"] = {
            "sha256": hashlib.sha256(b"{}").hexdigest(),
            "bytes": 2,
            "rows": None,
        }
        members["manifest.json"] = json.dumps(manifest).encode()

    return change


def test_a_newer_minor_may_add_members(bundle_path: Path, tmp_path: Path) -> None:
    """A 1.3 reader reads a 1.4 bundle with a member it does not know (digest checked)."""
    newer = Bundle.load(rewrite(bundle_path, tmp_path / "new.zip", _extra_member("1.4.0")))
    newer.verify()
    with pytest.raises(BundleError, match=r"unknown members extra.json in a bundle of schema 1.3"):
        Bundle.load(rewrite(bundle_path, tmp_path / "same.zip", _extra_member("1.3.3")))

    def bad_digest(members: dict[str, bytes]) -> None:
        _extra_member("1.4.0")(members)
        members["extra.json"] = b"[]"

    with pytest.raises(BundleError, match=r"extra\.json does not match its SHA-256"):
        Bundle.load(rewrite(bundle_path, tmp_path / "bad.zip", bad_digest))


# --- the archive reader refuses crafted archives before it decompresses them -----------------


def _entries(path: Path) -> dict[str, bytes]:
    with zipfile.ZipFile(path) as archive:
        return {name: archive.read(name) for name in archive.namelist()}


def _write_zip(
    path: Path, entries: list[tuple[str, bytes]], method: int = zipfile.ZIP_STORED
) -> Path:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # zipfile warns of a duplicate name
        with zipfile.ZipFile(path, "w", method) as archive:
            for name, blob in entries:
                archive.writestr(name, blob)
    return path


def _central_field(blob: bytes, offset: int, value: int) -> bytes:
    """The archive with a 2-byte field of every central-directory entry set to `value`
    (offset from the entry's signature: 6 version needed, 8 flags, 10 compression method)."""
    out = bytearray(blob)
    at = out.find(b"PK\x01\x02")
    while at != -1:
        out[at + offset : at + offset + 2] = value.to_bytes(2, "little")
        at = out.find(b"PK\x01\x02", at + 4)
    return bytes(out)


@pytest.mark.parametrize(
    ("offset", "value", "match"),
    [
        (6, 84, r"not a bundle archive \(zip file version 8\.4\)"),  # version needed
        (8, 1, "entries encrypted or of an unknown compression"),  # the encrypted flag
        (10, 99, "entries encrypted or of an unknown compression"),  # compression method
    ],
)
def test_refuses_archives_zipfile_cannot_read(
    bundle_path: Path, tmp_path: Path, offset: int, value: int, match: str
) -> None:
    """Headers a bit flip or an attacker can write, which zipfile would answer with
    NotImplementedError or RuntimeError: one BundleError, not a traceback."""
    crafted = tmp_path / "crafted.zip"
    crafted.write_bytes(_central_field(bundle_path.read_bytes(), offset, value))
    with pytest.raises(BundleError, match=match):
        Bundle.load(crafted)


@pytest.fixture
def opened(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The names of the entries decompressed since the test last cleared the list."""
    names: list[str] = []
    real_open = zipfile.ZipFile.open

    def spy(self: zipfile.ZipFile, name: Any, *args: Any, **kwargs: Any) -> Any:
        names.append(name.filename if isinstance(name, zipfile.ZipInfo) else name)
        return real_open(self, name, *args, **kwargs)

    monkeypatch.setattr(zipfile.ZipFile, "open", spy)
    return names


def _with_manifest(
    members: dict[str, bytes], edit: Callable[[dict], None]
) -> list[tuple[str, bytes]]:
    manifest = json.loads(members.pop("manifest.json"))
    edit(manifest)
    return [*members.items(), ("manifest.json", json.dumps(manifest).encode())]


def test_refuses_duplicate_entry_names(
    bundle_path: Path, tmp_path: Path, opened: list[str]
) -> None:
    members = _entries(bundle_path)
    crafted = _write_zip(
        tmp_path / "dup.zip", [*members.items(), ("steps.parquet", members["steps.parquet"])]
    )
    opened.clear()
    with pytest.raises(FormatError, match=r"duplicate entry names steps\.parquet"):
        read_archive(crafted)
    with pytest.raises(FormatError, match="duplicate entry names"):
        bundle_id(crafted)
    assert opened == []


def test_refuses_members_the_manifest_does_not_list(
    bundle_path: Path, tmp_path: Path, opened: list[str]
) -> None:
    crafted = _write_zip(tmp_path / "extra.zip", [*_entries(bundle_path).items(), ("x.bin", b"1")])
    opened.clear()
    with pytest.raises(BundleError, match="do not match the manifest"):
        Bundle.load(crafted)
    assert opened == ["manifest.json"]


def test_refuses_a_member_larger_than_recorded(
    bundle_path: Path, tmp_path: Path, opened: list[str]
) -> None:
    def shrink(manifest: dict) -> None:
        manifest["members"]["steps.parquet"]["bytes"] -= 1

    crafted = _write_zip(tmp_path / "big.zip", _with_manifest(_entries(bundle_path), shrink))
    opened.clear()
    with pytest.raises(FormatError, match=r"steps\.parquet holds \d+ bytes, more than"):
        read_archive(crafted)
    assert opened == ["manifest.json"]


def test_refuses_archives_over_the_size_cap(
    bundle_path: Path, tmp_path: Path, opened: list[str]
) -> None:
    size = bundle_path.stat().st_size
    with pytest.raises(FormatError, match="over the bundle size cap"):
        read_archive(bundle_path, max_bytes=size - 1)
    # A small archive that inflates past the cap (a compressed member of zeros) is refused
    # from its directory, before anything inflates.
    members = _entries(bundle_path)
    bomb = _write_zip(
        tmp_path / "bomb.zip",
        [*members.items(), ("zeros.bin", bytes(4 * size))],
        zipfile.ZIP_DEFLATED,
    )
    assert bomb.stat().st_size < 2 * size
    opened.clear()
    with pytest.raises(FormatError, match="uncompressed, over the cap"):
        read_archive(bomb, max_bytes=2 * size)
    assert opened == []


def test_bundle_id_is_the_manifest_digest(bundle_path: Path, tmp_path: Path) -> None:
    manifest = _entries(bundle_path)["manifest.json"]
    loaded = Bundle.load(bundle_path)
    assert loaded.bundle_id == bundle_id(bundle_path) == hashlib.sha256(manifest).hexdigest()
    # Provenance no digest of a member covers (here: the warnings) still changes the ID.
    edited = rewrite(
        bundle_path, tmp_path / "edited.zip", _manifest_edit(lambda m: m.update(warnings=["x"]))
    )
    assert Bundle.load(edited).bundle_id != loaded.bundle_id


def _as_1_1(members: dict[str, bytes]) -> None:
    """The bundle as 1.1.0 wrote it: the frontier in one row group, no 1.2.0 manifest keys."""
    frontier = pq.read_table(pa.BufferReader(members["frontier.parquet"]))
    buffer = io.BytesIO()
    pq.write_table(frontier, buffer)
    members["frontier.parquet"] = buffer.getvalue()
    manifest = json.loads(members["manifest.json"])
    manifest["schema_version"] = "1.1.0"
    for key in ("frontier", "late_fallback", "late_on_vehicle"):
        del manifest[key]
    manifest["members"]["frontier.parquet"].update(
        sha256=hashlib.sha256(members["frontier.parquet"]).hexdigest(),
        bytes=len(members["frontier.parquet"]),
    )
    members["manifest.json"] = json.dumps(manifest).encode()


def test_a_1_1_bundle_still_loads_whole(bundle_path: Path, tmp_path: Path) -> None:
    """1.2.0 reads one row group per grid RTT when first asked; a 1.1.0 frontier (one row
    group) is read whole at load, exact and uncapped, and verifies with the rules it was
    built by (late floors kept)."""
    new = Bundle.load(bundle_path)
    assert new.frontier(0) is new.frontier(0)  # built once, on first use
    old = Bundle.load(rewrite(bundle_path, tmp_path / "old.zip", _as_1_1))
    old.verify()
    for rtt in GRID:
        assert np.array_equal(old.frontier(rtt).utility, new.frontier(rtt).utility)
        assert old.allocate(150, rtt).services == new.allocate(150, rtt).services
    assert old.frontier(0).epsilon == 0.0 and not old.frontier(0).capped


def test_frontier_row_groups_are_one_per_grid_rtt(bundle_path: Path) -> None:
    with zipfile.ZipFile(bundle_path) as archive:
        file = pq.ParquetFile(pa.BufferReader(archive.read("frontier.parquet")))
    assert file.metadata.num_row_groups == len(GRID)
    for i, rtt in enumerate(GRID):
        assert set(file.read_row_group(i)["rtt_ms"].to_pylist()) == {rtt}


@pytest.fixture()
def capped_bundle(reference_tables: ReferenceTables, tmp_path: Path) -> Bundle:
    """The reference bundle on GRID with a cap of 16 frontier points: some RTTs capped."""
    path = tmp_path / "capped.zip"
    write_bundle(path, compile_rows(*reference_tables, Settings(rtt_ms=GRID, max_points=16)), [])
    bundle = Bundle.load(path)
    bundle.verify()
    return bundle


def test_a_capped_bundle_records_and_notes_its_bound(
    capped_bundle: Bundle, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An RTT whose frontier would exceed the cap is recorded with its bound. The lookup there
    says the bound; "auto" on a vehicle without an ILP solver (the base install) looks up too
    and says that no ILP could solve it exactly."""
    record = capped_bundle.manifest["frontier"]
    assert record["max_points"] == 16 and record["capped_rtt_ms"]
    at = record["capped_rtt_ms"][0]
    frontier = capped_bundle.frontier(at)
    assert frontier.capped and len(frontier) <= 16
    assert frontier.epsilon == record["epsilon_per_rtt"][GRID.index(at)] > 0.0
    bound = f"capped frontier at this RTT: within {frontier.epsilon:.3g} utility of the optimum"
    lookup = capped_bundle.allocate(150, at, "frontier")
    assert lookup.solver == "frontier" and lookup.note == bound
    monkeypatch.setattr(solvers, "installed_ilp", lambda: None)
    auto = capped_bundle.allocate(150, at)
    assert auto.solver == "frontier" and auto.note == f"{bound}; {NO_ILP}"
    assert auto.services == lookup.services


@needs_compile
def test_auto_solves_a_capped_rtt_with_the_installed_ilp(capped_bundle: Bundle) -> None:
    """Where the cap applied, "auto" solves the ILP (HiGHS first); elsewhere it looks up."""
    record = capped_bundle.manifest["frontier"]
    at = record["capped_rtt_ms"][0]
    frontier = capped_bundle.frontier(at)
    auto = capped_bundle.allocate(150, at)
    exact = capped_bundle.allocate(150, at, "highs")
    assert auto.solver == "highs" and exact.note is None
    assert auto.note == "capped frontier at this RTT: solved exactly by highs"
    assert auto.utility == exact.utility and auto.services == exact.services
    lookup = capped_bundle.allocate(150, at, "frontier")
    assert exact.utility - frontier.epsilon - 1e-9 <= lookup.utility <= exact.utility + 1e-9
    uncapped = next(r for r in GRID if r not in record["capped_rtt_ms"])
    assert capped_bundle.allocate(150, uncapped).solver == "frontier"


def test_auto_looks_up_when_the_ilp_fails(
    capped_bundle: Bundle, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A vehicle's allocation never raises: where the ILP at a capped RTT fails, "auto" answers
    from the lookup within the bound and says why; the ILP asked for by name raises."""

    def fails(*args: object, **kwargs: object) -> None:
        raise SolverError("highs stopped at its time limit of 2 s without a proven optimum")

    monkeypatch.setattr(solvers, "installed_ilp", lambda: "highs")
    monkeypatch.setattr(solvers, "allocate_ilp", fails)
    at = capped_bundle.manifest["frontier"]["capped_rtt_ms"][0]
    frontier = capped_bundle.frontier(at)
    auto = capped_bundle.allocate(150, at)
    assert auto.solver == "frontier"
    assert auto.note == (
        f"capped frontier at this RTT: within {frontier.epsilon:.3g} utility of the optimum; "
        "highs failed (highs stopped at its time limit of 2 s without a proven optimum), so "
        "this is the lookup"
    )
    assert auto.services == capped_bundle.allocate(150, at, "frontier").services
    with pytest.raises(SolverError, match="time limit"):
        capped_bundle.allocate(150, at, "highs")
