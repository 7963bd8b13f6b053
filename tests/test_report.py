"""`turbo-curves report`: the page's sections and figures, the replay summary, hostile names,
and the output rules (the browser test is tests/test_report_browser.py)."""

from __future__ import annotations

import base64
import html
import re
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from helpers import ReferenceTables, run
from hypothesis import given, settings
from hypothesis import strategies as st
from test_compile import CLOUD_ROWS, CONFIGURATIONS, VEHICLE_ROWS, write_synthetic

from curves import report
from curves.build import write_bundle
from curves.bundle import Bundle
from curves.compile import Settings, compile_rows
from curves.errors import CurvesInputError
from formats.metadata import with_metadata
from formats.tables import AccuracyRow, ConfigRow

GRID = tuple(float(r) for r in range(0, 151, 10))
FAST = ("--bandwidth", "0:1000:50", "--heatmap-rtt", "0:100:50")
PNG = b"\x89PNG\r\n\x1a\n"


def replay_summary() -> dict[str, Any]:
    """A summary in the shape of issue 21's `turbo-curves replay --json`."""
    metrics = {
        "mean_accuracy": 0.45,
        "late_fraction": 0.02,
        "frames": 3600,
        "offloaded_fraction": 0.8,
        "gain_over_b0": 0.05,
    }
    return {
        "traces": [{"name": "step.csv", "duration_s": 60.0, "mean_mbps": 120.5}],
        "policies": {
            "turbo": {**metrics, "services": {"front": {**metrics, "mean_accuracy": 0.47}}},
            "b0": {**metrics, "mean_accuracy": 0.4, "gain_over_b0": 0.0, "late_fraction": 0.0},
        },
    }


def _bundle(
    path: Path,
    rows: Sequence[ConfigRow],
    accuracies: Sequence[AccuracyRow],
) -> Path:
    write_bundle(path, compile_rows(rows, accuracies, Settings(rtt_ms=GRID)), [])
    return path


@pytest.fixture(scope="module")
def bundle(reference_tables: ReferenceTables, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _bundle(tmp_path_factory.mktemp("report") / "ref.curves.zip", *reference_tables)


def _images(page: str) -> list[bytes]:
    return [
        base64.b64decode(data)
        for data in re.findall(r'<img src="data:image/png;base64,([^"]+)"', page)
    ]


def test_the_page_has_every_section_and_figure(
    bundle: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "report.html"
    code, stdout, err = run(capsys, "report", str(bundle), "-o", str(out), *FAST)
    assert code == 0, err
    assert stdout == f"wrote {out}\n"
    page = out.read_text(encoding="utf-8")
    for heading in (
        "Provenance",
        "Service curves",
        "Allocation over bandwidth",
        "Gain over the on-vehicle models",
    ):
        assert f"<h2>{heading}</h2>" in page
    assert Bundle.load(bundle).bundle_id in page
    assert "Profiles" not in page and "Replay" not in page  # neither was given
    images = _images(page)
    assert len(images) == page.count("<figure>") == 3 + 3 + 1  # curves and policies at 3 RTTs
    assert all(png.startswith(PNG) for png in images)
    for rtt in (20, 50, 100):  # the default RTTs, all inside the grid
        assert f"<h3>RTT {rtt} ms</h3>" in page
    # self-contained: nothing loads from elsewhere, and the policy says so
    assert f'content="{report.CSP}"' in page
    assert "<script" not in page and "<link" not in page
    assert not re.search(r'(?:src|href)="(?!data:)', page)
    # figures explain their legends
    text = html.unescape(page)
    assert "Identical staircases overlap, so one line shows several services: front," in text
    assert "B0: every service on its on-vehicle model" in text
    assert "TURBO: the best step per service within B over every configuration" in text
    assert "Colour: TURBO's mean accuracy minus B0's" in text


def test_the_allocation_table_is_the_bundles_allocation(bundle: Path) -> None:
    b = Bundle.load(bundle)
    services = report.sim.bundle_services(b)
    section = report.allocation_section(b, services, 20.0, [0.0, 10.0, 100.0, 1000.0])
    rows = re.findall(r"<tr>(.*?)</tr>", section.split("<tbody>")[1])
    for row in rows:
        cells = re.findall(r"<td[^>]*>(.*?)</td>", row)
        chosen = b.allocate(float(cells[0].replace(",", "")), 20.0).services
        assert cells[1 : 1 + len(chosen)] == [c.config for c in chosen]


def test_profiles_show_their_stages_and_whether_the_bundle_used_them(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    vehicle = write_synthetic(tmp_path / "v.parquet", "vehicle", VEHICLE_ROWS, CONFIGURATIONS)
    cloud = write_synthetic(tmp_path / "c.parquet", "cloud", CLOUD_ROWS, CONFIGURATIONS)
    accuracy = tmp_path / "acc.csv"
    accuracy.write_text(
        "service,config,accuracy,source\nfront,ed1,0.40,published\n"
        "front,ed4-input-jpeg90,0.48,assumed\n"
    )
    built = tmp_path / "b.zip"
    argv = ["build", "--accuracy", str(accuracy), "--rtt", "0:140:10", "--statistic", "p99"]
    argv += ["--vehicle-profile", str(vehicle), "--cloud-profile", str(cloud), "-o", str(built)]
    assert run(capsys, *argv)[0] == 0
    other = write_synthetic(tmp_path / "o.parquet", "all", VEHICLE_ROWS, CONFIGURATIONS, run=2)
    out = tmp_path / "r.html"
    argv = [
        "report",
        str(built),
        "--profile",
        str(vehicle),
        "--profile",
        str(other),
        "-o",
        str(out),
    ]
    code, _, err = run(capsys, *argv, *FAST)
    assert code == 0, err
    page = out.read_text()
    assert "<h2>Profiles</h2>" in page
    assert "an input of this bundle (vehicle-profile)" in page
    assert "not an input of this bundle" in page
    for row in VEHICLE_ROWS:
        assert f"<td>{row['stage_id']}</td>" in page
    assert "<td>payload</td>" in page and '<td class="n">1.63</td>' in page  # bits_p99 in Mb


def test_the_replay_section_shows_the_summary(
    bundle: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    section = report.replay_section(replay_summary())
    assert "<td>step.csv</td>" in section and '<td class="n">120.5</td>' in section
    header = re.search(r"<tr><th>policy</th>(.*?)</tr>", section)
    assert header is not None
    assert re.findall(r"<th>(.*?)</th>", header[1]) == list(report.REPLAY_METRICS)
    assert "<h3>Per service</h3>" in section and '<td class="n">0.47</td>' in section
    assert '<td class="n">3,600</td>' in section
    # from a replay output's `turbo` metadata, through the CLI
    replay = tmp_path / "replay.parquet"
    table = with_metadata(pa.table({"t": [0.0]}), {"kind": "replay", "summary": replay_summary()})
    pq.write_table(table, replay)
    out = tmp_path / "r.html"
    argv = ["report", str(bundle), "--replay", str(replay), "--rtt", "20", "-o", str(out)]
    assert run(capsys, *argv, *FAST)[0] == 0
    assert "<h2>Replay</h2>" in out.read_text()


@pytest.mark.parametrize(
    ("summary", "message"),
    [
        ([], "is not an object"),
        ({"traces": []}, "needs a list 'traces' and an object 'policies'"),
        ({"traces": [{}], "policies": {"b0": {}}}, "trace 0 is not"),
        ({"traces": [], "policies": {"b0": []}}, "policy 'b0' is not an object"),
        ({"traces": [], "policies": {"b0": {"frames": "many"}}}, "policy 'b0' 'frames' is 'many'"),
        ({"traces": [], "policies": {"b0": {"late_fraction": float("nan")}}}, "not a number"),
        (
            {"traces": [], "policies": {"b0": {"services": [1]}}},
            "policy 'b0' services is not an object",
        ),
    ],
)
def test_a_malformed_replay_summary_is_refused(summary: object, message: str) -> None:
    with pytest.raises(CurvesInputError, match=re.escape(message)):
        report.replay_section(summary)


JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner, max_size=3)
    ),
    max_leaves=12,
)
SUMMARY_LIKE = st.fixed_dictionaries(
    {"traces": JSON, "policies": st.dictionaries(st.text(max_size=5), JSON, max_size=3)}
)


@settings(max_examples=300, deadline=None)
@given(JSON | SUMMARY_LIKE)
def test_any_replay_summary_renders_or_is_refused_in_one_line(summary: object) -> None:
    """A crafted metadata object: a page section or a CurvesInputError, never another
    exception, and nothing of it reaches the page unescaped."""
    try:
        section = report.replay_section(summary)
    except CurvesInputError as exc:
        assert "\n" not in str(exc)
        return
    assert "<script" not in section and section.startswith("<h2>Replay</h2>")


def test_a_replay_file_without_a_summary_is_refused(
    bundle: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    replay = tmp_path / "replay.parquet"
    pq.write_table(with_metadata(pa.table({"t": [0.0]}), {"kind": "replay"}), replay)
    out = tmp_path / "r.html"
    code, stdout, err = run(capsys, "report", str(bundle), "--replay", str(replay), "-o", str(out))
    assert code == 2 and stdout == "" and err.count("\n") == 1
    assert "has no replay summary" in err and not out.exists()


def test_names_from_files_are_text_not_markup(
    reference_tables: ReferenceTables, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    rows, accuracies = reference_tables
    # a tag, quotes and an ampersand (no "/" or space: curves.verify cannot read the notes of
    # inherited accuracies of such a service name)
    hostile = "<front>&\"'"
    renamed = [replace(a, service=hostile) if a.service == "front" else a for a in accuracies]
    b = _bundle(tmp_path / "h.zip", rows, renamed)
    out = tmp_path / "r.html"
    code, _, err = run(capsys, "report", str(b), "--rtt", "20", "-o", str(out), *FAST)
    assert code == 0, err
    page = out.read_text()
    assert "<front>" not in page
    assert "&lt;front&gt;&amp;&quot;&#x27;" in page


def test_b1_and_b2_left_out_and_a_b0_at_zero_are_explained(
    reference_tables: ReferenceTables, tmp_path: Path
) -> None:
    rows, accuracies = reference_tables
    # no ed4-image-raw (B1's configuration), and an ED1 slower than the SLO: B0 earns nothing
    rows = tuple(
        replace(r, t_exec_ms=200.0, t_vehicle_ms=200.0) if r.config == "ed1-vehicle" else r
        for r in rows
        if r.config != "ed4-image-raw"
    )
    cameras = [a for a in accuracies if a.service != "motion"]
    b = Bundle.load(_bundle(tmp_path / "b.zip", rows, cameras))
    section = report.allocation_section(b, report.sim.bundle_services(b), 20.0, [0.0, 100.0])
    assert "B1 and B2 are left out: service front offers no cloud configuration" in section
    assert "B0 is 0 because every on-vehicle model misses its SLO" in section
    assert "missing its 150 ms SLO on the machine it was profiled on" in section


def test_default_rtts_are_those_within_the_grid(
    reference_tables: ReferenceTables, tmp_path: Path
) -> None:
    rows, accuracies = reference_tables
    short = tmp_path / "short.zip"
    write_bundle(short, compile_rows(rows, accuracies, Settings(rtt_ms=(30.0, 40.0))), [])
    b = Bundle.load(short)
    assert report.report_rtts(b, None) == (30.0,)  # none of 20, 50, 100: the first grid RTT
    assert report.report_rtts(b, [35.0]) == (35.0,)
    with pytest.raises(CurvesInputError, match="outside the bundle's grid"):
        report.report_rtts(b, [45.0])


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--rtt", "500"], "outside the bundle's grid"),
        (["--rtt", "20,x"], "--rtt: 'x' is not a duration"),
        (["--bandwidth", "10:0:1"], "is empty"),
        (["--profile", "missing.parquet"], "no such profile file"),
        (["--replay", "missing.parquet"], "not a readable Parquet file"),
    ],
)
def test_bad_input_writes_nothing(
    bundle: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], message: str
) -> None:
    out = tmp_path / "r.html"
    code, stdout, err = run(capsys, "report", str(bundle), "-o", str(out), *argv)
    assert code == 2 and stdout == "" and err.count("\n") == 1 and message in err
    assert list(tmp_path.iterdir()) == []


def test_the_output_is_never_an_input(
    bundle: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    copy = tmp_path / "b.zip"
    copy.write_bytes(bundle.read_bytes())
    profile = write_synthetic(tmp_path / "v.parquet", "vehicle", VEHICLE_ROWS, CONFIGURATIONS)
    sidecar = next(tmp_path.glob("v.samples.*.parquet"))
    for target, extra in (
        (copy, []),
        (profile, ["--profile", str(profile)]),
        (sidecar, ["--profile", str(profile)]),
    ):
        before = target.read_bytes()
        code, _, err = run(capsys, "report", str(copy), *extra, "-o", str(target))
        assert code == 2 and "refusing to overwrite it" in err
        assert target.read_bytes() == before
