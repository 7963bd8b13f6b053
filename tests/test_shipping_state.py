"""The vehicle's state folder: every load checks the install against the signed metadata
(overwritten, bit-flipped, relinked, record edited: each noticed, and repaired by the next
fetch), a bundle that cannot allocate is never preferred, and fetch removes only what its
record lists, moving anything else in its way to quarantine/."""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import pyarrow as pa
import pytest
from helpers import needs_compile
from hostile import assert_refused, digests, run_main
from shipping_sites import (
    ROOT,
    Site,
    assert_in_use,
    bundles,
    installed_site,
    refused_url,
    served,
    site,
    tree,
    with_steps,
)

import curves.bundle
from curves.bundle import Bundle
from curves.cli import main
from curves.errors import BundleError
from formats.bundle import bundle_id
from formats.state import BUNDLE, BUNDLES, DOWNLOADS, QUARANTINE, RECORD, TARGET
from shipping.vehicle import FetchRefused

pytestmark = pytest.mark.vehicle
__all__ = ["bundles", "installed_site", "served", "site"]  # fixtures


@pytest.fixture
def updated(installed_site: Site, bundles: list[Path]) -> Site:
    """A vehicle with bundles[1] as `current` and bundles[0] as `previous`."""
    installed_site.publish(bundles[1])
    assert installed_site.fetch().status == "installed"
    return installed_site


def _current(site: Site) -> Path:
    return site.state / "current" / BUNDLE


def _flip(path: Path, at: int = 200) -> None:
    data = bytearray(path.read_bytes())
    data[at] ^= 0x01
    path.write_bytes(bytes(data))


def _overwrite(site: Site, bundles: list[Path]) -> None:
    shutil.copyfile(bundles[2], _current(site))  # a whole, valid bundle nobody signed


def _bit_flip(site: Site, bundles: list[Path]) -> None:
    _flip(_current(site))


def _truncate(site: Site, bundles: list[Path]) -> None:
    os.truncate(_current(site), 1000)


def _outside(site: Site, bundles: list[Path]) -> None:
    """`current` -> a folder outside the state folder holding a self-consistent install."""
    forged = site.state.parent / "forged"
    forged.mkdir()
    shutil.copyfile(bundles[2], forged / BUNDLE)
    record = json.loads((site.state / "current" / TARGET).read_text())
    record["custom"]["bundle_id"] = bundle_id(bundles[2])
    (forged / TARGET).write_text(json.dumps(record))
    (site.state / "current").unlink()
    (site.state / "current").symlink_to(forged)


def _dotdot(site: Site, bundles: list[Path]) -> None:
    name = os.readlink(site.state / "current")
    (site.state / "current").unlink()
    (site.state / "current").symlink_to(f"{BUNDLES}/../{name}")


def _swapped(site: Site, bundles: list[Path]) -> None:
    """current <-> previous: the older install made current again."""
    old, new = os.readlink(site.state / "previous"), os.readlink(site.state / "current")
    for link, target in (("current", old), ("previous", new)):
        (site.state / link).unlink()
        (site.state / link).symlink_to(target)


def _edit_record(change: Callable[[dict[str, object]], None]) -> Callable[[Site, list[Path]], None]:
    def edit(site: Site, bundles: list[Path]) -> None:
        path = site.state / "current" / TARGET
        record = json.loads(path.read_text())
        change(record)
        path.write_text(json.dumps(record))

    return edit


def _record_garbage(site: Site, bundles: list[Path]) -> None:
    (site.state / "current" / TARGET).write_text("{not json")


def _record_and_bundle(site: Site, bundles: list[Path]) -> None:
    """An unsigned bundle, and a record edited to say it is what was installed."""
    _overwrite(site, bundles)
    _edit_record(lambda r: r.update(length=bundles[2].stat().st_size))(site, bundles)


TAMPERS = {
    "overwrite": (_overwrite, "the signed length is"),
    "bit flip": (_bit_flip, "SHA-256 differs from the signed one"),
    "truncate": (_truncate, "the signed length is"),
    "current outside": (_outside, "points outside the state folder"),
    "current via ..": (_dotdot, "points outside the state folder"),
    "swapped links": (_swapped, "older than previous"),
    "record says another bundle": (
        _edit_record(lambda r: r["custom"].update(bundle_id="0" * 64)),  # type: ignore[attr-defined]
        "records bundle 0000000000000000",
    ),
    "record says another hash": (
        _edit_record(lambda r: r.update(hashes={"sha256": "0" * 64})),
        "disagrees with the signed metadata",
    ),
    "record says another target": (
        _edit_record(lambda r: r.update(target="car/elsewhere.curves.zip")),
        "does not list target 'car/elsewhere.curves.zip'",
    ),
    "record not JSON": (_record_garbage, "not JSON"),
    "record and bundle replaced": (_record_and_bundle, "disagrees with the signed metadata"),
}


@pytest.mark.parametrize("tamper", TAMPERS, ids=list(TAMPERS))
def test_a_tampered_install_is_noticed_at_load_and_repaired_by_the_next_fetch(
    updated: Site, bundles: list[Path], tamper: str
) -> None:
    change, needle = TAMPERS[tamper]
    change(updated, bundles)
    loaded = Bundle.load_installed(updated.state)
    assert loaded.bundle_id == bundle_id(bundles[0 if tamper != "swapped links" else 1])
    assert loaded.install_note is not None and needle in loaded.install_note, loaded.install_note
    assert loaded.install_note.startswith("using previous: ")
    result = updated.fetch()
    assert result.status == "installed"  # never "already current" on a damaged install
    assert (result.repaired is None) == (tamper == "swapped links"), result.repaired
    assert_in_use(updated, bundles[1])
    assert updated.installed_id("previous") == bundle_id(bundles[0])
    assert updated.fetch().status == "current"


def test_an_edited_record_does_not_block_the_next_update(
    updated: Site, bundles: list[Path]
) -> None:
    """A record rewritten to claim the bundle about to be published: the fetch still installs
    it, because "current" is decided by the freshly verified metadata, not by the record."""
    updated.publish(bundles[2])
    newest = json.loads((updated.repo / "metadata" / "timestamp.json").read_text())
    assert newest["signed"]["version"] > 1
    claim = {"bundle_id": bundle_id(bundles[2]), "sequence": 99, "vehicle_class": "car"}
    _edit_record(
        lambda r: r.update(target=f"car/{bundle_id(bundles[2])}.curves.zip", custom=claim)
    )(updated, bundles)
    assert updated.fetch().status == "installed"
    assert_in_use(updated, bundles[2])


def test_a_record_without_length_and_hash_is_checked_against_the_signed_metadata(
    updated: Site, bundles: list[Path]
) -> None:
    """What a record written before they were recorded holds: the signed metadata decides."""
    _edit_record(lambda r: [r.pop("length"), r.pop("hashes")])(updated, bundles)
    assert_in_use(updated, bundles[1])
    _flip(_current(updated))
    assert "SHA-256 differs" in str(Bundle.load_installed(updated.state).install_note)


def test_neither_install_usable_is_one_line(updated: Site, bundles: list[Path]) -> None:
    _flip(_current(updated))
    _flip(updated.state / "previous" / BUNDLE)
    with pytest.raises(BundleError) as raised:
        Bundle.load_installed(updated.state)
    message = str(raised.value)
    assert "\n" not in message and message.count("SHA-256 differs") == 2
    (updated.state / "tuf" / "targets.json").unlink()
    with pytest.raises(BundleError, match=r"targets\.json: missing"):
        Bundle.load_installed(updated.state)


# --- a bundle that cannot allocate ---------------------------------------------------------


def _nan_utility(table: pa.Table) -> pa.Table:
    index = table.schema.get_field_index("utility")
    nan = pa.array([float("nan")] * table.num_rows, pa.float64())
    return table.set_column(index, table.schema.field(index), nan)


def _no_steps(table: pa.Table) -> pa.Table:
    return table.slice(0, 0)


@pytest.mark.parametrize(
    ("edit", "needle"),
    [
        (_nan_utility, "steps hold a utility that is not a finite number"),
        (_no_steps, "has no steps at 0 ms"),
    ],
    ids=["NaN utilities", "empty steps"],
)
def test_a_signed_bundle_that_cannot_allocate_is_not_preferred(
    installed_site: Site,
    bundles: list[Path],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    edit: Callable[[pa.Table], pa.Table],
    needle: str,
) -> None:
    """Digests match, but Bundle.load refuses it (so publish and fetch do); signed and
    installed anyway (a publisher and a vehicle that skipped those checks), load_installed
    keeps the previous bundle, which can allocate."""
    broken = with_steps(bundles[1], tmp_path / "broken.curves.zip", edit)
    with pytest.raises(BundleError, match=needle):
        Bundle.load(broken)
    with monkeypatch.context() as patched:
        patched.setattr(Bundle, "verify", lambda self: None)
        patched.setattr(curves.bundle._PerRtt, "_check_steps", lambda self, steps: None)
        installed_site.publish(broken)
        assert installed_site.fetch().status == "installed"
    assert installed_site.installed_id() == bundle_id(broken)
    loaded = Bundle.load_installed(installed_site.state)
    assert loaded.bundle_id == bundle_id(bundles[0])
    assert needle in str(loaded.install_note)


def test_the_reference_bundle_can_allocate(bundles: list[Path]) -> None:
    from curves.installed import cannot_allocate

    assert all(cannot_allocate(Bundle.load(b)) is None for b in bundles)


# --- what fetch removes, and what it moves aside ------------------------------------------


def test_fetch_moves_what_it_did_not_write_aside_and_deletes_none_of_it(
    updated: Site, bundles: list[Path]
) -> None:
    state = updated.state
    (state / DOWNLOADS).mkdir()
    (state / DOWNLOADS / "notes.txt").write_text("mine")
    (state / BUNDLES / "mine").mkdir()
    (state / BUNDLES / "mine" / "data.bin").write_bytes(b"\1\2")
    (state / "previous").unlink()
    (state / "previous").mkdir()  # a folder of the user's where a link of fetch's was
    (state / "previous" / "keep.txt").write_text("also mine")
    updated.publish(bundles[2])
    result = updated.fetch()
    assert result.status == "installed"
    moved = dict(result.quarantined)
    assert set(moved) == {str(state / DOWNLOADS), str(state / "previous")}
    assert Path(moved[str(state / DOWNLOADS)], "notes.txt").read_text() == "mine"
    assert Path(moved[str(state / "previous")], "keep.txt").read_text() == "also mine"
    assert all(Path(q).is_relative_to(state / QUARANTINE) for q in moved.values())
    assert (state / BUNDLES / "mine" / "data.bin").read_bytes() == b"\1\2"  # not in the way
    assert_in_use(updated, bundles[2])
    assert updated.installed_id("previous") == bundle_id(bundles[1])
    assert not (state / DOWNLOADS).exists()


def test_a_refused_fetch_changes_nothing_in_the_state_folder(
    updated: Site, bundles: list[Path]
) -> None:
    """Nothing is removed or moved before the repository answers: a leftover download (the
    record lists it) and a user's file stay while the repository is unreachable."""
    state = updated.state
    (state / DOWNLOADS).mkdir()
    (state / DOWNLOADS / BUNDLE).write_bytes(b"partial")
    record = json.loads((state / RECORD).read_text())
    record["written"] += [DOWNLOADS, f"{DOWNLOADS}/{BUNDLE}"]
    (state / RECORD).write_text(json.dumps(record))
    (state / "mine.txt").write_text("mine")
    before = tree(state)
    with pytest.raises(FetchRefused, match="connection refused"):
        Site(updated.repo, updated.keys, refused_url(), updated.root, state).fetch()
    assert tree(state) == before
    assert updated.fetch().status == "current"
    assert not (state / DOWNLOADS).exists()  # the record's leftover, gone after contact
    assert not (state / QUARANTINE).exists()


def test_a_fetch_that_installs_nothing_leaves_no_new_folder(
    site: Site, bundles: list[Path], tmp_path: Path
) -> None:
    site.publish(bundles[0], vehicle_class="truck")
    with pytest.raises(FetchRefused, match="no bundle for vehicle class car"):
        site.fetch()
    assert not site.state.exists()
    with pytest.raises(FetchRefused, match="connection refused"):
        Site(site.repo, site.keys, refused_url(), site.root, tmp_path / "a" / "b" / "c").fetch()
    assert not (tmp_path / "a").exists()
    site.state.mkdir()
    with pytest.raises(FetchRefused, match="no bundle for vehicle class car"):
        site.fetch()
    assert list(site.state.iterdir()) == []


def test_nothing_is_removed_through_a_link_out_of_the_state_folder(
    updated: Site, bundles: list[Path], tmp_path: Path
) -> None:
    """bundles/ made a link to a folder elsewhere, holding a file the record lists as a
    leftover: the link is moved aside, the file elsewhere stays."""
    state, elsewhere = updated.state, tmp_path / "elsewhere"
    shutil.move(state / BUNDLES, elsewhere)
    (state / BUNDLES).symlink_to(elsewhere)
    leftover = f".{'a' * 64}.tmp"
    (elsewhere / leftover).write_text("not fetch's")
    record = json.loads((state / RECORD).read_text())
    record["written"].append(f"{BUNDLES}/{leftover}")
    (state / RECORD).write_text(json.dumps(record))
    result = updated.fetch()
    assert result.status == "installed" and str(state / BUNDLES) in dict(result.quarantined)
    assert (elsewhere / leftover).read_text() == "not fetch's"
    assert_in_use(updated, bundles[1])


def test_a_corrupt_fetch_record_lists_nothing_and_is_moved_aside(
    updated: Site, bundles: list[Path]
) -> None:
    (updated.state / RECORD).write_text('{"kind": "turbo-vehicle-state", "written": "all"}')
    updated.publish(bundles[2])
    result = updated.fetch()
    assert str(updated.state / RECORD) in dict(result.quarantined)
    assert_in_use(updated, bundles[2])
    assert updated.installed_id("previous") == bundle_id(bundles[1])


# --- outputs inside a state folder ---------------------------------------------------------


@pytest.mark.parametrize("where", ["current/bundle.curves.zip", "bundles/x.json", "y.json"])
def test_export_refuses_an_output_inside_a_state_folder(
    updated: Site, bundles: list[Path], capsys: pytest.CaptureFixture[str], where: str
) -> None:
    before, files = tree(updated.state), digests(updated.state)
    out = updated.state / where
    code, err = run_main(main, ["export", str(bundles[2]), "--json", "-o", str(out)], capsys)
    assert_refused(
        code, err, prog="turbo-curves", needle="inside the vehicle state folder",
        folder=updated.state, before=files,
    )  # fmt: skip
    assert tree(updated.state) == before


@needs_compile
def test_build_refuses_an_output_inside_a_state_folder(
    updated: Site, capsys: pytest.CaptureFixture[str]
) -> None:
    reference = ROOT / "artifacts" / "reference"
    inputs = ["--config-table", str(reference / "turbo-authors-configs.parquet"),
              "--accuracy", str(reference / "reference-accuracy.csv")]  # fmt: skip
    before, files = tree(updated.state), digests(updated.state)
    out = updated.state / "current" / BUNDLE  # what `current` installs, through the link
    code, err = run_main(main, ["build", *inputs, "-o", str(out)], capsys)
    assert_refused(
        code, err, prog="turbo-curves", needle="inside the vehicle state folder",
        folder=updated.state, before=files,
    )  # fmt: skip
    assert tree(updated.state) == before
