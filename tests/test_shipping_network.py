"""Slow retrieval: servers on 127.0.0.1 that drip, stall, hold the headers back, cut a file
short or refuse the connection. `fetch` ends at its deadline (`--timeout`), names the file
that was too slow, and keeps the installed bundle; nothing new is left in the state folder."""

from __future__ import annotations

import json
import re
import time
from dataclasses import replace
from http.server import SimpleHTTPRequestHandler
from pathlib import Path

import pytest
from shipping_sites import (
    Site,
    assert_in_use,
    bundles,
    installed_site,
    misbehaving,
    refused_url,
    serve,
    served,
    site,
    tree,
)
from tuf.api import exceptions

from curves.cli import main
from formats.state import BUNDLES, DOWNLOADS, LINKS
from shipping.fetcher import DeadlineFetcher
from shipping.vehicle import FetchRefused

pytestmark = pytest.mark.vehicle
__all__ = ["bundles", "installed_site", "served", "site"]  # fixtures

DEADLINE_S = 1.0
"""The --timeout of these fetches: short, so each test ends soon after it."""


def _installed_parts(site: Site) -> dict[str, str]:
    """The state folder but for tuf/ (which a refresh that got that far updates)."""
    return {p: d for p, d in tree(site.state).items() if p.startswith((BUNDLES, *LINKS))}


@pytest.mark.parametrize("how", ["drip", "stall", "headers"])
def test_a_slow_timestamp_ends_at_the_deadline_and_changes_nothing(
    installed_site: Site, bundles: list[Path], how: str
) -> None:
    installed_site.publish(bundles[1])
    before = tree(installed_site.state)
    with misbehaving(installed_site.repo, "timestamp.json", how) as url:
        slow = replace(installed_site, url=url)
        with pytest.raises(FetchRefused) as refused:
            slow.fetch(timeout_s=DEADLINE_S)
    message = str(refused.value)
    assert "SlowRetrievalError: metadata/timestamp.json was too slow" in message, message
    assert f"deadline of {DEADLINE_S:g} s (--timeout)" in message
    assert tree(installed_site.state) == before
    assert_in_use(installed_site, bundles[0])
    assert installed_site.fetch().status == "installed"  # the repository itself is fine


def test_a_slow_bundle_ends_at_the_deadline_and_keeps_the_old_one(
    installed_site: Site, bundles: list[Path]
) -> None:
    installed_site.publish(bundles[1])
    served_name = installed_site.served(bundles[1]).name
    before = _installed_parts(installed_site)
    too_slow = re.escape(f"targets/car/{served_name} was too slow")
    with (
        misbehaving(installed_site.repo, served_name, "drip") as url,
        pytest.raises(FetchRefused, match=too_slow),
    ):
        replace(installed_site, url=url).fetch(timeout_s=DEADLINE_S)
    assert _installed_parts(installed_site) == before
    assert not (installed_site.state / DOWNLOADS).exists()
    assert_in_use(installed_site, bundles[0])


def test_connection_refused_is_reported_as_such(installed_site: Site) -> None:
    before = tree(installed_site.state)
    with pytest.raises(FetchRefused) as refused:
        replace(installed_site, url=refused_url()).fetch(timeout_s=DEADLINE_S)
    message = str(refused.value)
    assert "DownloadError: metadata/2.root.json: connection refused by 127.0.0.1:" in message
    assert "slow" not in message
    assert tree(installed_site.state) == before


class _Short(SimpleHTTPRequestHandler):
    """Announces a 1000-byte timestamp.json, sends 10 bytes and closes; 404 for the rest of
    metadata/ but the first root version."""

    def log_message(self, format: str, *args: object) -> None:
        pass

    def do_GET(self) -> None:
        if self.path.endswith("timestamp.json"):
            self.send_response(200)
            self.send_header("Content-Length", "1000")
            self.end_headers()
            self.wfile.write(b"{" * 10)
        else:
            super().do_GET()


def test_a_file_cut_short_and_an_http_error_are_download_errors(
    installed_site: Site, bundles: list[Path]
) -> None:
    installed_site.publish(bundles[1])
    with (
        serve(installed_site.repo, _Short) as url,
        pytest.raises(FetchRefused, match=r"timestamp\.json: the connection closed after 10"),
    ):
        replace(installed_site, url=url).fetch(timeout_s=DEADLINE_S * 10)
    (installed_site.repo / "metadata" / "timestamp.json").unlink()
    with pytest.raises(FetchRefused, match=r"timestamp\.json: HTTP 404"):
        installed_site.fetch()
    assert_in_use(installed_site, bundles[0])


def test_each_request_waits_at_most_its_own_timeout(installed_site: Site) -> None:
    """A stall inside a long deadline ends after the per-request timeout (here 0.2 s)."""
    with misbehaving(installed_site.repo, "timestamp.json", "stall") as url:
        deadline = time.monotonic() + 300
        fetcher = DeadlineFetcher(url, deadline, timeout_s=300, request_timeout_s=0.2)
        with pytest.raises(exceptions.SlowRetrievalError, match=r"no data for 0\.2 s"):
            b"".join(fetcher.fetch(f"{url}/metadata/timestamp.json"))


def test_cli_fetch_timeout_and_json(
    installed_site: Site, bundles: list[Path], capsys: pytest.CaptureFixture[str]
) -> None:
    site = installed_site
    args = ["fetch", "--root", str(site.root), "--state", str(site.state), "--vehicle-class",
            "car", "--json"]  # fmt: skip
    with misbehaving(site.repo, "timestamp.json", "stall") as url:
        assert main([*args, "--repo", url, "--timeout", "0.5"]) == 1
    captured = capsys.readouterr()
    refused = json.loads(captured.out)
    assert refused["status"] == "refused" and "timestamp.json was too slow" in refused["reason"]
    assert refused["in_use"]["link"] == "current"
    assert refused["in_use"]["bundle_id"] == site.installed_id()
    assert len(captured.err.strip().splitlines()) == 1 and "stays in use" in captured.err
    site.publish(bundles[1])
    assert main([*args, "--repo", site.url]) == 0
    done = json.loads(capsys.readouterr().out)
    assert done["status"] == "installed" and done["bundle_id"] == site.installed_id()
    assert done["sequence"] == 3 and done["repaired"] is None and done["quarantined"] == []
    assert set(done) == {"status", "target", "bundle_id", "sequence", "seconds", "repaired",
                         "quarantined"}  # fmt: skip
    assert main([*args, "--repo", site.url]) == 0
    assert json.loads(capsys.readouterr().out)["status"] == "current"
    for bad in ("0", "-1", "nan", "inf", "soon"):
        assert main([*args, "--repo", site.url, "--timeout", bad]) == 2
        assert "--timeout" in capsys.readouterr().err


def test_fetch_help_states_the_exit_codes_and_the_default_timeout(
    capsys: pytest.CaptureFixture[str],
) -> None:
    with pytest.raises(SystemExit):
        main(["fetch", "--help"])
    text = capsys.readouterr().out
    for line in ("0    installed", "1    refused", "2    bad input", "130  interrupted"):
        assert line in text, text
    assert "(default 300)" in text and "--vehicle-class" in text
