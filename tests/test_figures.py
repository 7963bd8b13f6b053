"""What the figures say: legends that explain the policies, identical curves drawn once under
all their names, late on-vehicle models in one short note (and as B0's reason where B0 is 0),
the factors figure's own title. Read from the SVG's text (one comment per line of text)."""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import pytest
from helpers import ReferenceTables, run

from curves.build import write_bundle
from curves.compile import Settings, compile_rows, rtt_grid

CAMERAS = "front, front_left, front_right, side_left, side_right"


def _texts(svg: Path) -> list[str]:
    """The figure's lines of text, in drawing order."""
    return re.findall(r"<!-- (.*?) -->", svg.read_text())


def _late_bundle(tmp_path: Path, reference_tables: ReferenceTables, motion_late: bool) -> Path:
    """The reference tables with ED1 at the demo CPU's 413.8 ms (and MotionCNN at 35.2 s)."""
    rows, accuracy = reference_tables
    slow = {"ed1-vehicle": 413.8, **({"motioncnn-vehicle": 35200.0} if motion_late else {})}
    rows = tuple(
        dataclasses.replace(r, t_exec_ms=slow[r.config], t_vehicle_ms=slow[r.config])
        if r.config in slow
        else r
        for r in rows
    )
    path = tmp_path / f"late-{motion_late}.curves.zip"
    write_bundle(path, compile_rows(rows, accuracy, Settings(rtt_ms=rtt_grid(0, 60, 20))), [])
    return path


@pytest.fixture(scope="module")
def late(tmp_path_factory, reference_tables) -> Path:
    return _late_bundle(tmp_path_factory.mktemp("late"), reference_tables, motion_late=True)


def test_curves_figure_draws_identical_cameras_once_and_notes_lateness_briefly(
    late, tmp_path, capsys
):
    out = tmp_path / "c.svg"
    assert run(capsys, "plot", str(late), "--rtt", "20", "-o", str(out))[0] == 0
    texts = _texts(out)
    # two legend entries, the cameras' wrapped over two lines
    assert f"{CAMERAS} (identical)" in " ".join(texts) and "motion" in texts
    assert not any(t in {"front", "side_left"} for t in texts)
    notes = " ".join(texts[texts.index("service utility $f_s(U_s)$") + 1 :])
    late_ed1 = "Late on the vehicle profiled: ed1-vehicle takes 413.8 ms against a 150 ms SLO"
    assert f"{late_ed1} on {CAMERAS};" in notes
    assert "motioncnn-vehicle takes 35200 ms against a 250 ms SLO on motion" in notes
    # the demo's seven sentences were ~25 lines of small type: now the provenance and one note
    title = texts.index("Service utility curves at RTT 20 ms")
    assert title - texts.index("service utility $f_s(U_s)$") - 1 <= 5


def test_policies_are_explained_and_b0_says_why_it_is_zero(late, tmp_path, capsys):
    out = tmp_path / "s.svg"
    argv = ["simulate", str(late), "--bandwidth", "0:1000:50", "--rtt", "20", "-o", str(out)]
    assert run(capsys, *argv)[0] == 0
    texts = _texts(out)
    assert "B0: on-vehicle only (0: each is late, see below)" in texts
    assert "B1: ed4-image-raw for all (motion: mtr-tracks-raw)" in texts
    assert "B2: ed4-input-jpeg90 for all (motion: mtr-tracks-raw)" in texts
    assert "TURBO: optimal allocation" in texts
    notes = " ".join(texts)
    assert "B1, B2 split the bandwidth equally (B/n each) between the services" in notes
    assert "Mean accuracy across services vs bandwidth, RTT 20 ms" in texts
    assert run(capsys, *argv, "--split", "maxmin")[0] == 0
    assert "B1, B2 split the bandwidth max-min fair" in " ".join(_texts(out))


def test_b0_above_zero_gets_no_reason(reference_tables, tmp_path, capsys):
    bundle = _late_bundle(tmp_path, reference_tables, motion_late=False)
    out = tmp_path / "s.svg"
    argv = ["simulate", str(bundle), "--bandwidth", "0:500:100", "--rtt", "20", "-o", str(out)]
    assert run(capsys, *argv)[0] == 0
    assert "B0: on-vehicle only" in _texts(out)  # motion's MotionCNN is in time: B0 is not 0


def test_factors_have_their_own_title_and_legend(late, tmp_path, capsys):
    out = tmp_path / "f.svg"
    argv = ["simulate", str(late), "--factors", "--bandwidth", "0:3000:500", "--rtt", "20"]
    assert run(capsys, *argv, "-o", str(out))[0] == 0
    texts = _texts(out)
    assert "Factor analysis: what each part of TURBO adds, RTT 20 ms" in texts
    assert {"D1: uncompressed, shared", "D2: uncompressed, optimal allocation"} <= set(texts)
    assert "D3: + compression (= TURBO)" in texts
    assert "D1 split the bandwidth equally" in " ".join(texts)


def test_the_heatmap_says_what_b0_and_turbo_are(late, tmp_path, capsys):
    out = tmp_path / "h.svg"
    argv = ["simulate", str(late), "--heatmap", "--bandwidth", "0:1000:500", "--rtt", "0:40:20"]
    assert run(capsys, *argv, "-o", str(out))[0] == 0
    notes = " ".join(_texts(out))
    assert "B0: on-vehicle models only. TURBO: any configuration per service" in notes
    assert "Late on the vehicle profiled" in notes
