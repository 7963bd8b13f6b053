"""The report in a real headless browser (Chromium, DevTools protocol over a pipe): it renders
with no console error, loads nothing from the network, and every figure is a loaded image."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from chromium import CHROMIUM, open_page
from helpers import run
from test_compile import CONFIGURATIONS, VEHICLE_ROWS, write_synthetic
from test_report import replay_summary

from formats.metadata import with_metadata

pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="chromium is not installed (CI installs it: .ci/run)"
)


def _local(url: str) -> bool:
    return url.startswith(("file:", "data:"))


def test_the_report_renders_with_every_figure_and_no_error(
    reference_bundle_path: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    profile = write_synthetic(tmp_path / "v.parquet", "vehicle", VEHICLE_ROWS, CONFIGURATIONS)
    replay = tmp_path / "replay.parquet"
    pq.write_table(
        with_metadata(pa.table({"t": [0.0]}), {"kind": "replay", "summary": replay_summary()}),
        replay,
    )
    out = tmp_path / "report.html"
    argv = [
        "report",
        str(reference_bundle_path),
        "--profile",
        str(profile),
        "--replay",
        str(replay),
    ]
    code, _, err = run(capsys, *argv, "-o", str(out))
    assert code == 0, err
    page = open_page(out)
    assert page.console_errors == []
    assert page.dialogs == [] and page.scripts == 0
    assert page.requests and all(_local(url) for url in page.requests)
    assert page.figures == len(page.images) == 7  # curves and policies at 20, 50, 100 ms; heatmap
    for image in page.images:
        assert image["complete"] and image["width"] > 0 and image["height"] > 0, image
        assert image["alt"]


def test_the_harness_sees_errors_and_broken_images(tmp_path: Path) -> None:
    """What the test above asserts can fail: a console error, an exception and an image that
    does not decode are all seen."""
    broken = tmp_path / "broken.html"
    broken.write_text(
        "<!DOCTYPE html><html><body><figure><img src='data:image/png;base64,AAAA' alt='x'>"
        "</figure><script>console.error('seen'); undefined_function();</script></body></html>"
    )
    page = open_page(broken)
    assert any("seen" in e for e in page.console_errors)
    assert any("undefined_function" in e or "Uncaught" in e for e in page.console_errors)
    assert page.scripts == 1 and page.figures == 1
    assert page.images[0]["width"] == 0
