"""Concurrent writers: repository commands hold the repository's lock from reading the
metadata to writing it, fetches hold the state folder's; a second one waits (bounded) or is
refused with one line. No target is lost and the winner never fails."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from hostile import assert_refused, digests, run_main
from shipping_sites import (
    Site,
    assert_in_use,
    bundles,
    installed_site,
    make_site,
    served,
    site,
    wait_until,
)
from tuf.api.metadata import Metadata

from curves.cli import main
from formats import outputs
from formats.bundle import bundle_id
from formats.outputs import output_lock
from formats.state import RECORD
from shipping import repository, vehicle
from shipping.vehicle import FetchRefused

pytestmark = pytest.mark.vehicle
__all__ = ["bundles", "installed_site", "served", "site"]  # fixtures


def _in_threads(*calls: Callable[[], Any]) -> list[Any]:
    """Run the calls at once, one thread each; their results (or the exception each raised)."""
    results: list[Any] = [None] * len(calls)
    start = threading.Barrier(len(calls))

    def run(i: int) -> None:
        start.wait()
        try:
            results[i] = calls[i]()
        except BaseException as exc:
            results[i] = exc

    threads = [threading.Thread(target=run, args=(i,)) for i in range(len(calls))]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return results


def _slowed(monkeypatch: pytest.MonkeyPatch, module: Any, name: str, seconds: float = 0.3) -> None:
    """`module.name` takes `seconds` longer: a window in which a writer without the lock
    would read what the other is about to replace."""
    real = getattr(module, name)

    def slow(*args: Any, **kwargs: Any) -> Any:
        found = real(*args, **kwargs)
        time.sleep(seconds)
        return found

    monkeypatch.setattr(module, name, slow)


def _targets(site: Site) -> dict[str, int]:
    """Each signed target of the newest targets metadata and its sequence."""
    signed = Metadata.from_file(str(site.newest("targets"))).signed
    return {path: info.custom["sequence"] for path, info in signed.targets.items()}


def test_two_publishes_at_once_both_land(
    installed_site: Site, bundles: list[Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    site = installed_site
    _slowed(monkeypatch, repository, "_read_state")
    results = _in_threads(lambda: site.publish(bundles[1]), lambda: site.publish(bundles[2]))
    assert all(isinstance(r, repository.Published) for r in results), results
    assert sorted(r.custom["sequence"] for r in results) == [3, 4]
    assert set(_targets(site)) == {f"car/{bundle_id(b)}.curves.zip" for b in bundles}
    newest = max(results, key=lambda r: r.custom["sequence"])
    monkeypatch.undo()
    assert site.fetch().status == "installed"
    assert site.installed_id() == newest.custom["bundle_id"]


def test_a_writer_that_cannot_get_the_lock_in_time_is_refused_with_one_line(
    installed_site: Site,
    bundles: list[Path],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    site = installed_site
    monkeypatch.setattr(repository, "LOCK_WAIT_S", 0.2)
    with output_lock(site.repo / "metadata"):
        before = digests(tmp_path)
        for argv in (
            ["publish", str(bundles[1]), "--repo", str(site.repo), "--keys", str(site.keys)],
            ["repo", "resign", str(site.repo), "--keys", str(site.keys)],
            ["repo", "rotate-root", str(site.repo), "--keys", str(site.keys)],
            ["repo", "init", str(site.repo), "--keys", str(tmp_path / "keys2")],
        ):
            code, err = run_main(main, argv, capsys)
            assert_refused(
                code, err, prog="turbo-curves", needle="another process is writing it",
                folder=tmp_path, before=before,
            )  # fmt: skip
            assert "waited 0.2 s" in err
    assert not (tmp_path / "keys2").exists()


def test_a_waiting_writer_goes_on_when_the_lock_is_released(
    installed_site: Site, bundles: list[Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    site = installed_site
    waiting = threading.Event()
    real_flock = outputs.fcntl.flock

    def noting_flock(fd: int, operation: int) -> None:
        try:
            real_flock(fd, operation)
        except BlockingIOError:  # a lock someone holds: the publish is waiting
            waiting.set()
            raise

    monkeypatch.setattr(outputs.fcntl, "flock", noting_flock)
    with output_lock(site.repo / "metadata"):
        thread = threading.Thread(target=site.publish, args=(bundles[1],))
        thread.start()
        wait_until(waiting.is_set, "publish waits for the lock")
        assert len(_targets(site)) == 1  # nothing written while it waits
    thread.join()
    assert set(_targets(site)) == {f"car/{bundle_id(b)}.curves.zip" for b in bundles[:2]}


def test_two_inits_of_one_repository(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _slowed(monkeypatch, repository, "_check_dirs")
    repo = tmp_path / "repo"
    results = _in_threads(
        lambda: repository.init(repo, tmp_path / "k1"),
        lambda: repository.init(repo, tmp_path / "k2"),
    )
    won = [i for i, r in enumerate(results) if isinstance(r, Path)]
    assert len(won) == 1, results
    lost = results[1 - won[0]]
    assert isinstance(lost, repository.ShippingInputError) and "already a repository" in str(lost)
    assert not (tmp_path / f"k{2 - won[0]}").exists()  # the loser left no key behind


def test_two_fetches_into_one_state_folder(
    site: Site, bundles: list[Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    site.publish(bundles[0])
    _slowed(monkeypatch, vehicle, "_install")
    results = _in_threads(site.fetch, site.fetch)
    assert sorted(r.status for r in results) == ["current", "installed"], results
    assert_in_use(site, bundles[0])


def test_a_fetch_waits_for_another_only_until_its_deadline(
    installed_site: Site, capsys: pytest.CaptureFixture[str]
) -> None:
    site = installed_site
    before = digests(site.state)
    running = r"another fetch into .* is still running"
    with output_lock(site.state / RECORD), pytest.raises(FetchRefused, match=running):
        site.fetch(timeout_s=0.2)
    assert digests(site.state) == before
    assert site.fetch().status == "current"


def test_a_publish_during_a_fetch(
    installed_site: Site, bundles: list[Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The fetch has read the repository's metadata when the publish lands: it installs what
    it verified, without an error, and the next fetch installs the new bundle."""
    site = installed_site
    site.publish(bundles[1])
    refreshed, published = threading.Event(), threading.Event()
    real = vehicle._current

    def pause(*args: Any) -> Any:
        refreshed.set()
        assert published.wait(60)
        return real(*args)

    monkeypatch.setattr(vehicle, "_current", pause)
    results: list[Any] = []
    thread = threading.Thread(target=lambda: results.append(site.fetch()))
    thread.start()
    wait_until(refreshed.is_set, "the fetch has refreshed")
    site.publish(bundles[2])
    published.set()
    thread.join()
    assert results[0].status == "installed" and results[0].custom["bundle_id"] == bundle_id(
        bundles[1]
    )
    monkeypatch.undo()
    assert site.fetch().status == "installed"
    assert_in_use(site, bundles[2])
    assert set(_targets(site)) == {f"car/{bundle_id(b)}.curves.zip" for b in bundles}


def test_fetches_of_two_vehicles_at_once(tmp_path: Path, served: str, bundles: list[Path]) -> None:
    site = make_site(tmp_path, served)
    site.publish(bundles[0])
    other = Site(site.repo, site.keys, site.url, site.root, tmp_path / "vehicle2")
    results = _in_threads(site.fetch, other.fetch)
    assert [r.status for r in results] == ["installed", "installed"], results
