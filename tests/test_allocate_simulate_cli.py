"""`turbo-curves allocate` and `simulate`: output shapes, units, and bad input (exit 2)."""

from __future__ import annotations

import csv
import io
import json
import subprocess
import sys
from pathlib import Path

import pytest
from bundle_files import rewrite
from helpers import ReferenceTables, run

from curves.build import write_bundle
from curves.bundle import Bundle
from curves.compile import Settings, compile_rows, rtt_grid
from curves.units import parse_bandwidth_mbps, parse_range

ALLOCATION_KEYS = {"bandwidth_mbps", "rtt_ms", "solver", "utility", "services"}
ROW_KEYS = ["policy", "bandwidth_mbps", "rtt_ms", "mean_accuracy"]


@pytest.fixture(scope="module")
def bundle(tmp_path_factory: pytest.TempPathFactory, reference_tables: ReferenceTables) -> Path:
    rows, accuracy = reference_tables
    path = tmp_path_factory.mktemp("cli") / "ref.curves.zip"
    write_bundle(path, compile_rows(rows, accuracy, Settings(rtt_ms=rtt_grid(0, 100, 10))), [])
    return path


# --- units and ranges -----------------------------------------------------------------------


@pytest.mark.parametrize(
    ("text", "mbps"),
    [("150", 150.0), ("150Mbps", 150.0), ("1.5Gbps", 1500.0), ("800 kbps", 0.8), ("2e8bps", 200.0)],
)
def test_bandwidth_units(text: str, mbps: float) -> None:
    assert parse_bandwidth_mbps(text) == pytest.approx(mbps)


def test_ranges() -> None:
    assert parse_range("0:1Gbps:250Mbps", parse_bandwidth_mbps, "--bandwidth", "Mbps") == (
        0.0,
        250.0,
        500.0,
        750.0,
        1000.0,
    )
    assert parse_range("7", parse_bandwidth_mbps, "--bandwidth", "Mbps") == (7.0,)


# --- allocate -------------------------------------------------------------------------------


def test_allocate_text(bundle: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, "allocate", str(bundle), "--bandwidth", "150", "--rtt", "20")
    assert code == 0
    assert "ed4-input-jpeg90" in out and "mtr-tracks-raw" in out and "utility" in out
    assert len(out.splitlines()) == 1 + 1 + 6 + 2  # heading, columns, services, total, utility


@pytest.mark.parametrize("solver", ["frontier", "pulp", "highs"])
def test_allocate_json(bundle: Path, capsys: pytest.CaptureFixture[str], solver: str) -> None:
    code, out, _ = run(
        capsys,
        *("allocate", str(bundle), "--bandwidth", "0.15Gbps", "--rtt", "0.02s", "--json"),
        *("--solver", solver),
    )
    shape = json.loads(out)
    assert code == 0 and set(shape) == ALLOCATION_KEYS and shape["solver"] == solver
    assert (shape["bandwidth_mbps"], shape["rtt_ms"]) == (150.0, 20.0)
    api = Bundle.load(bundle).allocate(bandwidth_mbps=150, rtt_ms=20, solver=solver)
    assert shape["utility"] == pytest.approx(api.utility)
    for service in shape["services"]:
        assert set(service) == {"service", "config", "bandwidth_mbps", "accuracy"}
    assert sum(s["bandwidth_mbps"] for s in shape["services"]) <= 150.0 * (1 + 1e-9)


def test_allocate_between_and_above_the_grid(
    bundle: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, out, _ = run(
        capsys, "allocate", str(bundle), "--bandwidth", "150", "--rtt", "15ms", "--json"
    )
    between = json.loads(out)
    assert code == 0 and between["rtt_ms"] == 15.0
    assert between["note"] == "RTT 15 ms is between grid points: used the curves for 20 ms"
    code, out, _ = run(
        capsys, "allocate", str(bundle), "--bandwidth", "150", "--rtt", "120", "--json"
    )
    above = json.loads(out)
    assert code == 0 and above["fallback"] == "RTT 120 ms exceeds the curves' 100 ms"
    assert all(s["bandwidth_mbps"] == 0.0 for s in above["services"])
    code, out, _ = run(capsys, "allocate", str(bundle), "--bandwidth", "150", "--rtt", "120")
    assert "fallback: RTT 120 ms exceeds" in out


def test_highs_banner_stays_off_json_stdout(bundle: Path) -> None:
    # A fresh process: HiGHS prints its banner on first use only.
    argv = ["allocate", str(bundle), "--bandwidth", "150", "--rtt", "20", "--solver", "highs"]
    done = subprocess.run(
        [sys.executable, "-m", "curves.cli", *argv, "--json"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert json.loads(done.stdout)["solver"] == "highs"


@pytest.mark.parametrize("solver", ["pulp", "highs"])
def test_a_failing_solver_is_one_line_and_exit_2(
    bundle: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, solver: str
) -> None:
    import curves.solvers

    monkeypatch.setattr(curves.solvers, "ILP_TIME_LIMIT_S", 0.0)  # stops before an optimum
    argv = ["allocate", str(bundle), "--bandwidth", "150", "--rtt", "20", "--solver", solver]
    code, out, err = run(capsys, *argv)
    assert code == 2 and out == ""
    assert err.startswith(f"turbo-curves: error: {solver}")
    assert "time limit of 0 s" in err and "Optimal" not in err
    assert err.count("\n") == 1


def _failing_verify(bundle: Path, tmp_path: Path) -> Path:
    """The manifest is not digested: a changed SLO loads, but its curves no longer follow."""

    def change_slo(members: dict[str, bytes]) -> None:
        manifest = json.loads(members["manifest.json"])
        manifest["slo_ms"]["detection"] = 140.0
        members["manifest.json"] = json.dumps(manifest).encode()

    return rewrite(bundle, tmp_path / "edited.zip", change_slo)


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["--bandwidth", "fast", "--rtt", "20"], "--bandwidth: 'fast' is not a bandwidth"),
        (["--bandwidth", "15MBps", "--rtt", "20"], "is not a bandwidth"),
        (["--bandwidth", "-1", "--rtt", "20"], "--bandwidth '-1' is negative"),
        (["--bandwidth", "1e999", "--rtt", "20"], "not a finite number"),
        (["--bandwidth", "nan", "--rtt", "20"], "is not a bandwidth"),
        (["--bandwidth", "150", "--rtt", "soon"], "--rtt: 'soon' is not a duration"),
        (["--bandwidth", "150", "--rtt=-3ms"], "--rtt '-3ms' is negative"),
        (["--bandwidth", "0:100:5", "--rtt", "20"], "is not a bandwidth"),
        (["--bandwidth", "150", "--rtt", "20", "--solver", "cplex"], "invalid choice"),
    ],
)
def test_allocate_bad_input(
    bundle: Path, capsys: pytest.CaptureFixture[str], argv: list[str], match: str
) -> None:
    try:
        code, out, err = run(capsys, "allocate", str(bundle), *argv)
    except SystemExit as exit_info:  # argparse
        code, (out, err) = int(exit_info.code or 0), capsys.readouterr()
    assert code == 2 and out == ""
    assert err.startswith("turbo-curves: error: ") and err.count("\n") == 1 and match in err


def test_allocate_refuses_bundles_that_fail_verification(
    bundle: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    edited = _failing_verify(bundle, tmp_path)
    for argv in (
        ["allocate", str(edited), "--bandwidth", "150", "--rtt", "20"],
        ["simulate", str(edited), "--bandwidth", "0:100:50"],
        ["allocate", str(tmp_path / "missing.zip"), "--bandwidth", "150", "--rtt", "20"],
    ):
        code, out, err = run(capsys, *argv)
        assert code == 2 and out == "" and err.count("\n") == 1, err
        assert err.startswith("turbo-curves: error: ")


# --- simulate -------------------------------------------------------------------------------


def test_simulate_json_rows(bundle: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, "simulate", str(bundle), "--bandwidth", "0:1000:250", "--json")
    rows = json.loads(out)
    assert code == 0 and all(list(r) == ROW_KEYS for r in rows)
    assert [r["policy"] for r in rows[::5]] == ["B0", "B1", "B2", "TURBO"]
    assert {r["rtt_ms"] for r in rows} == {20.0}
    turbo = [r["mean_accuracy"] for r in rows if r["policy"] == "TURBO"]
    b0 = [r["mean_accuracy"] for r in rows if r["policy"] == "B0"]
    assert turbo[0] == pytest.approx(b0[0]) and turbo[-1] > b0[-1] + 0.1


def test_simulate_uses_the_vehicles_grid_rule(
    bundle: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Found in review: simulate recompiled at the exact RTT, so above the grid TURBO gained
    where `allocate` falls back to on-vehicle. Now it does what the vehicle does, says so,
    and --exact-rtt recomputes."""
    argv = ["simulate", str(bundle), "--bandwidth", "0:3000:1500", "--json"]
    code, out, err = run(capsys, *argv, "--rtt", "15")
    rows = json.loads(out)
    assert code == 0
    assert {r["note"] for r in rows} == {
        "RTT 15 ms is between grid points: used the curves for 20 ms"
    }
    assert err == (
        "turbo-curves: note: RTTs between grid points used the next grid point's curves: "
        "15 -> 20 ms.\n"
    )
    code, out, _ = run(capsys, *argv, "--rtt", "20")
    at_20 = json.loads(out)
    assert [r["mean_accuracy"] for r in rows] == [r["mean_accuracy"] for r in at_20]
    code, out, err = run(capsys, *argv, "--rtt", "101")
    above = json.loads(out)
    assert code == 0 and "RTTs above the grid ran on the vehicle: 101 ms." in err
    assert len({r["mean_accuracy"] for r in above}) == 1  # every policy on the vehicle
    assert all(r["fallback"].startswith("RTT 101 ms exceeds the bundle's grid") for r in above)
    api = Bundle.load(bundle).allocate(bandwidth_mbps=3000, rtt_ms=101)
    assert above[-1]["mean_accuracy"] == pytest.approx(
        sum(c.accuracy for c in api.services) / len(api.services)
    )
    code, out, err = run(capsys, *argv, "--rtt", "101", "--exact-rtt")
    exact = json.loads(out)
    assert code == 0 and err == "" and all(list(r) == ROW_KEYS for r in exact)
    turbo = [r["mean_accuracy"] for r in exact if r["policy"] == "TURBO"]
    assert turbo[-1] > above[-1]["mean_accuracy"] + 0.01
    code, out, err = run(
        capsys, "simulate", str(bundle), "--bandwidth", "150", "--csv", "--rtt", "15"
    )
    assert code == 0 and list(next(csv.DictReader(io.StringIO(out)))) == ROW_KEYS
    assert "15 -> 20 ms" in err


def test_simulate_csv_and_cloud_config_options(
    bundle: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["simulate", str(bundle), "--bandwidth", "3.5Gbps", "--csv"]
    code, out, _ = run(capsys, *argv, "--b1-config", "ed2-image-raw")
    rows = list(csv.DictReader(io.StringIO(out)))
    assert code == 0 and list(rows[0]) == ROW_KEYS
    b1 = {r["policy"]: float(r["mean_accuracy"]) for r in rows}["B1"]
    # 3.5 Gbps / 6 = 583 Mbps a service: ED2 on the raw image (621.5 Mbps at 20 ms) fits no
    # camera, the motion transformer does; ED4 (335.6) and ED2 (162.4) on the raw input fit.
    assert b1 == pytest.approx((5 * 0.401 + 0.3995) / 6)
    code, out, _ = run(
        capsys, *argv, "--b1-config", "ed4-input-raw", "--b1-config", "front=ed2-input-raw"
    )
    b1 = {r["policy"]: float(r["mean_accuracy"]) for r in csv.DictReader(io.StringIO(out))}["B1"]
    assert b1 == pytest.approx((0.434 + 4 * 0.492 + 0.3995) / 6)


def test_simulate_figures(bundle: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    b = str(bundle)
    for argv, name in (
        (["--bandwidth", "0:1000:50"], "policies.png"),
        (["--heatmap", "--bandwidth", "0:1000:100", "--rtt", "0:100:25"], "heat.png"),
        (["--factors", "--bandwidth", "0:2000:100"], "factors.svg"),
    ):
        code, out, _ = run(capsys, "simulate", b, *argv, "-o", str(tmp_path / name))
        assert code == 0 and out == f"wrote {tmp_path / name}\n"
    assert (tmp_path / "heat.png").read_bytes().startswith(b"\x89PNG")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["factors.svg", "heat.png", "policies.png"]
    code, out, err = run(
        capsys,
        "simulate",
        b,
        "--factors",
        "--bandwidth",
        "0:2000:1000",
        "--json",
        "-o",
        str(tmp_path / "f.png"),
    )
    assert code == 0 and "wrote" in err
    assert [r["policy"] for r in json.loads(out)] == ["D1"] * 3 + ["D2"] * 3 + ["D3"] * 3


def test_simulate_heatmap_text(bundle: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, out, _ = run(capsys, "simulate", str(bundle), "--heatmap", "--bandwidth", "0:150:150")
    lines = out.splitlines()
    assert code == 0 and lines[0].split() == [
        "RTT",
        "[ms]",
        "B",
        "[Mbps]",
        "B0",
        "TURBO",
        "gain",
        "[pt]",
    ]
    assert len(lines) == 1 + 2 * 21  # two bandwidths at RTTs 0, 5, ..., 100 ms
    gain_at_20ms_150mbps = float(lines[1 + 2 * 4 + 1].split()[-1])
    assert gain_at_20ms_150mbps > 5.0


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["--bandwidth", "0:10"], "neither a value nor START:STOP:STEP"),
        (["--bandwidth", "10:0:1"], "is empty"),
        (["--bandwidth", "0:10:0"], "step must be positive"),
        (["--bandwidth=-10:10:1"], "starts below 0 Mbps"),
        (["--bandwidth", "0:1e9:1e-3"], "more than 1,000,000 points"),
        (["--bandwidth", "0:x:1"], "--bandwidth: 'x' is not a bandwidth"),
        (["--rtt=-5:10:5"], "starts below 0 ms"),
        (["--rtt", "0:100:5:1"], "neither a value nor START:STOP:STEP"),
        (["--b1-config", "ed9-image-raw"], "offers no cloud configuration 'ed9-image-raw'"),
        (["--b1-config", "rear=ed4-image-raw"], "the bundle has no service rear"),
        (["--heatmap", "--b2-config", "ed4-image-png"], "apply to the baseline comparison"),
        (["--heatmap", "--factors"], "not allowed with"),
        (["--json", "--csv"], "not allowed with"),
        (["-o", "fig.xyz"], "unknown image format 'xyz'"),
    ],
)
def test_simulate_bad_input(
    bundle: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], match: str
) -> None:
    argv = [a.replace("fig.xyz", str(tmp_path / "fig.xyz")) for a in argv]
    try:
        code, out, err = run(capsys, "simulate", str(bundle), "-o", str(tmp_path / "f.png"), *argv)
    except SystemExit as exit_info:  # argparse
        code, (out, err) = int(exit_info.code or 0), capsys.readouterr()
    assert code == 2 and out == ""
    assert err.startswith("turbo-curves: error: ") and err.count("\n") == 1 and match in err
    assert list(tmp_path.iterdir()) == []
