"""Bundle round trip, verification of tampered bundles, and allocation from a bundle."""

from __future__ import annotations

import hashlib
import io
import json
import math
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from curves.bundle import Bundle, InputFile, write_bundle
from curves.compile import Compilation, Settings, compile_rows, rtt_grid
from curves.errors import BundleError, CurvesInputError
from curves.tables import read_accuracy_table, read_config_table

REFERENCE = Path(__file__).resolve().parents[1] / "artifacts" / "reference"
GRID = rtt_grid(0, 160, 10)


@pytest.fixture(scope="module")
def compilation() -> Compilation:
    rows = (
        read_config_table(REFERENCE / "turbo-authors-configs.parquet").rows
        + read_config_table(REFERENCE / "motion-configs.parquet").rows
    )
    accuracies = read_accuracy_table(REFERENCE / "reference-accuracy.csv")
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
    assert manifest["schema_version"] == "1.0.0"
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
        (150, None, "not a number"),
    ],
)
def test_allocate_never_raises_on_bad_readings(
    bundle: Bundle, bandwidth: object, rtt: object, reason: str
) -> None:
    result = bundle.allocate(bandwidth, rtt)  # type: ignore[arg-type]
    assert result.fallback is not None and reason in result.fallback
    assert all(c.bandwidth_bps == 0.0 for c in result.services)


def test_curves_outside_the_grid(bundle: Bundle) -> None:
    assert bundle.curves(12.5) == bundle.curves(20)
    for rtt in (-1.0, 170.0):
        with pytest.raises(CurvesInputError, match="outside the bundle's grid"):
            bundle.curves(rtt)


# --- tampering ----------------------------------------------------------------------------


def rewrite(src: Path, dst: Path, change: Callable[[dict[str, bytes]], None]) -> Path:
    with zipfile.ZipFile(src) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    change(members)
    with zipfile.ZipFile(dst, "w") as archive:
        for name, blob in members.items():
            archive.writestr(name, blob)
    return dst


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
        manifest["members"]["steps.parquet"]["sha256"] = hashlib.sha256(
            buffer.getvalue()
        ).hexdigest()
        members["manifest.json"] = json.dumps(manifest).encode()


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda m: _steps_edit(m, rehash=False), "does not match its SHA-256"),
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


def test_not_a_bundle(tmp_path: Path) -> None:
    (tmp_path / "x.zip").write_text("hello")
    with pytest.raises(BundleError, match="not a bundle archive"):
        Bundle.load(tmp_path / "x.zip")
    with pytest.raises(BundleError, match="no such bundle"):
        Bundle.load(tmp_path / "missing.zip")
