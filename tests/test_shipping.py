"""Signed shipping: a TUF repository served over HTTP on 127.0.0.1, and vehicles that refuse
TUF's attack list while the installed bundle keeps loading, and install atomically."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
from collections.abc import Callable
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any

import pytest
from bundle_files import rewrite
from cryptography.hazmat.primitives.serialization import load_pem_private_key
from securesystemslib.signer import CryptoSigner
from shipping_sites import (
    ROOT,
    Site,
    bundles,
    installed_site,
    make_site,
    serve,
    served,
    site,
)
from tuf.api.metadata import Metadata, MetaFile

from curves.bundle import Bundle
from curves.cli import main
from formats.bundle import SCHEMA_VERSION as BUNDLE_SCHEMA_VERSION
from formats.bundle import bundle_id
from formats.state import BUNDLE, DOWNLOADS
from shipping import repository, vehicle
from shipping.vehicle import FetchRefused, installed

pytestmark = pytest.mark.vehicle
__all__ = ["bundles", "installed_site", "served", "site"]  # fixtures


def _assert_refused(site: Site, still: Path, match: str) -> None:
    """The fetch is refused, `still` stays installed and loads, nothing else is installed."""
    before = sorted((site.state / "bundles").iterdir())
    with pytest.raises(FetchRefused, match=match):
        site.fetch()
    assert site.installed_id() == bundle_id(still)
    assert Bundle.load_installed(site.state).manifest == Bundle.load(still).manifest
    assert sorted((site.state / "bundles").iterdir()) == before


def _signer(site: Site, role: str) -> CryptoSigner:
    key = next(site.keys.glob(f"{role}.*.pem"))
    return CryptoSigner(load_pem_private_key(key.read_bytes(), password=None))


def _resign(
    path: Path, change: Callable[[Any], None], *signers: CryptoSigner, out: Path | None = None
) -> None:
    """Edit the signed part of a metadata file, bump its version and sign it anew (into
    `out`, default the same file)."""
    metadata: Metadata[Any] = Metadata.from_file(str(path))
    change(metadata.signed)
    metadata.signed.version += 1
    metadata.signatures.clear()
    for signer in signers:
        metadata.sign(signer, append=True)
    (out or path).write_bytes(metadata.to_bytes())


# --- the happy path -----------------------------------------------------------------------


def test_three_publishes_install_in_turn(site: Site, bundles: list[Path]) -> None:
    for i, bundle in enumerate(bundles):
        published = site.publish(bundle)
        assert published.custom["sequence"] == i + 2
        result = site.fetch()
        assert result.status == "installed"
        assert result.custom == published.custom
        assert Bundle.load_installed(site.state).rtt_grid_ms == Bundle.load(bundle).rtt_grid_ms
    assert site.fetch().status == "current"
    previous = installed(site.state, "previous")
    assert previous is not None and previous.bundle_id == bundle_id(bundles[1])
    assert {p.name for p in (site.state / "bundles").iterdir()} == {
        bundle_id(b) for b in bundles[1:]
    }
    custom = published.custom
    assert custom["vehicle_class"] == "car"
    assert custom["bundle_schema_version"] == BUNDLE_SCHEMA_VERSION
    assert custom["services"] == list(Bundle.load(bundles[2]).services)
    assert custom["rtt_grid_ms"] == {"first": "0.0", "last": "100.0", "points": 3}


def test_private_keys_stay_in_keydir_with_owner_only_permissions(site: Site) -> None:
    keys = sorted(site.keys.glob("*.pem"))
    assert [k.name.split(".")[0] for k in keys] == ["root", "snapshot", "targets", "timestamp"]
    assert all(stat.S_IMODE(k.stat().st_mode) == 0o600 for k in keys)
    assert not any(b"PRIVATE" in f.read_bytes() for f in site.repo.rglob("*") if f.is_file())


# --- TUF's attacks: each refused, the installed bundle still loading ----------------------


def test_arbitrary_software_a_target_changed_after_signing(
    installed_site: Site, bundles: list[Path]
) -> None:
    installed_site.publish(bundles[1])
    served = installed_site.served(bundles[1])
    data = bytearray(served.read_bytes())
    data[100] ^= 0xFF
    served.write_bytes(bytes(data))
    _assert_refused(installed_site, bundles[0], "LengthOrHashMismatch")


def test_endless_data_a_target_longer_than_signed(
    installed_site: Site, bundles: list[Path]
) -> None:
    installed_site.publish(bundles[1])
    with installed_site.served(bundles[1]).open("ab") as f:
        f.write(b"\0" * 1_000_000)
    _assert_refused(installed_site, bundles[0], "DownloadLengthMismatch")


def test_rollback_to_an_older_timestamp(installed_site: Site, bundles: list[Path]) -> None:
    old = installed_site.metadata("timestamp.json").read_bytes()
    installed_site.publish(bundles[1])
    assert installed_site.fetch().status == "installed"
    installed_site.metadata("timestamp.json").write_bytes(old)  # the state before bundles[1]
    with pytest.raises(FetchRefused, match="BadVersionNumber"):
        installed_site.fetch()
    assert installed_site.installed_id() == bundle_id(bundles[1])


def test_rollback_to_an_older_snapshot_even_with_the_timestamp_key(
    installed_site: Site, bundles: list[Path]
) -> None:
    site = installed_site
    site.publish(bundles[1])
    site.fetch()
    older = int(site.newest("snapshot").name.split(".")[0]) - 1
    site.publish(bundles[2])

    def point_at_older(signed: Any) -> None:
        signed.snapshot_meta = MetaFile(version=older)

    _resign(site.metadata("timestamp.json"), point_at_older, _signer(site, "timestamp"))
    _assert_refused(site, bundles[1], "BadVersionNumber")


def test_rollback_to_older_targets_even_with_snapshot_and_timestamp_keys(
    installed_site: Site, bundles: list[Path]
) -> None:
    site = installed_site
    site.publish(bundles[1])
    site.fetch()
    targets_version = int(site.newest("targets").name.split(".")[0])
    site.publish(bundles[2])
    snapshot = site.newest("snapshot")

    def older_targets(signed: Any) -> None:
        signed.meta["targets.json"] = MetaFile(version=targets_version - 1)

    _resign(snapshot, older_targets, _signer(site, "snapshot"))
    new_snapshot = snapshot.with_name(f"{int(snapshot.name.split('.')[0]) + 1}.snapshot.json")
    snapshot.rename(new_snapshot)

    def point_at_new(signed: Any) -> None:
        signed.snapshot_meta = MetaFile(version=int(new_snapshot.name.split(".")[0]))

    _resign(site.metadata("timestamp.json"), point_at_new, _signer(site, "timestamp"))
    _assert_refused(site, bundles[1], "BadVersionNumber")


def test_freeze_an_expired_timestamp(installed_site: Site, bundles: list[Path]) -> None:
    site = installed_site
    site.publish(bundles[1])

    def expired(signed: Any) -> None:
        signed.expires = datetime.now(timezone.utc).replace(microsecond=0) - timedelta(minutes=1)

    _resign(site.metadata("timestamp.json"), expired, _signer(site, "timestamp"))
    _assert_refused(site, bundles[0], "ExpiredMetadata")


def test_metadata_signed_by_an_untrusted_key(installed_site: Site, bundles: list[Path]) -> None:
    site = installed_site
    site.publish(bundles[1])
    stranger = CryptoSigner.generate_ed25519()
    _resign(site.metadata("timestamp.json"), lambda signed: None, stranger)
    _assert_refused(site, bundles[0], "UnsignedMetadata")


def test_targets_below_threshold(tmp_path: Path, served: str, bundles: list[Path]) -> None:
    site = make_site(tmp_path, served, thresholds={"targets": 2})
    site.publish(bundles[0])
    assert site.fetch().status == "installed"
    site.publish(bundles[1])
    targets = site.newest("targets")
    metadata: Metadata[Any] = Metadata.from_file(str(targets))
    assert len(metadata.signatures) == 2
    metadata.signatures.popitem()
    targets.write_bytes(metadata.to_bytes())
    _assert_refused(site, bundles[0], "signed by 1/2")


def test_mix_and_match_a_snapshot_with_targets_of_another_version(
    installed_site: Site, bundles: list[Path]
) -> None:
    site = installed_site
    site.publish(bundles[1])
    newest = site.newest("targets")
    older = newest.with_name(f"{int(newest.name.split('.')[0]) - 1}.targets.json")
    newest.write_bytes(older.read_bytes())
    _assert_refused(site, bundles[0], "BadVersionNumber")


def test_a_bundle_for_another_vehicle_class(installed_site: Site, bundles: list[Path]) -> None:
    site = installed_site
    site.publish(bundles[1], vehicle_class="truck")
    assert site.fetch().status == "current"  # the newest car bundle is still bundles[0]
    assert site.installed_id() == bundle_id(bundles[0])
    site.publish(bundles[2])
    # A mirror serving the truck bundle where the car's is signed: refused by its hash.
    site.served(bundles[2]).write_bytes(site.served(bundles[1], "truck").read_bytes())
    _assert_refused(site, bundles[0], "LengthMismatch")


def test_a_repository_with_no_bundle_for_the_class_installs_nothing(
    site: Site, bundles: list[Path]
) -> None:
    site.publish(bundles[0], vehicle_class="truck")
    with pytest.raises(FetchRefused, match="no bundle for vehicle class car"):
        site.fetch()
    assert installed(site.state) is None


def test_a_signed_bundle_that_fails_its_own_checks(
    installed_site: Site, bundles: list[Path], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def other_slo(members: dict[str, bytes]) -> None:
        manifest = json.loads(members["manifest.json"])
        manifest["slo_ms"]["detection"] = 999.0
        members["manifest.json"] = json.dumps(manifest).encode()

    bad = rewrite(bundles[1], tmp_path / "bad.zip", other_slo)
    with monkeypatch.context() as patched:  # a publisher that skipped verify
        patched.setattr(Bundle, "verify", lambda self: None)
        installed_site.publish(bad)
    _assert_refused(installed_site, bundles[0], "fails the bundle's own checks")


def test_an_unreachable_repository_leaves_the_bundle_in_use(
    tmp_path: Path, bundles: list[Path]
) -> None:
    (tmp_path / "repo").mkdir()
    with serve(tmp_path / "repo") as url:
        site = make_site(tmp_path, url)
        site.publish(bundles[0])
        site.fetch()
        site.publish(bundles[1])
    _assert_refused(site, bundles[0], "Connection refused|SlowRetrieval|DownloadError")


# --- root rotation ------------------------------------------------------------------------


def test_a_vehicle_with_the_old_root_follows_a_rotation(
    installed_site: Site, bundles: list[Path]
) -> None:
    site = installed_site
    old_root_keys = set(site.keys.glob("root.*.pem"))
    assert repository.rotate_root(site.repo, site.keys) == 2
    assert repository.rotate_root(site.repo, site.keys, threshold=2) == 3
    site.publish(bundles[1])
    assert site.fetch().status == "installed"
    trusted = Metadata.from_file(str(site.state / "tuf" / "root.json"))
    assert trusted.signed.version == 3
    assert trusted.signed.roles["root"].threshold == 2
    assert not {f.name.split(".")[1] for f in old_root_keys} & set(trusted.signed.keys)


def test_a_new_root_signed_only_by_new_keys_is_refused(
    installed_site: Site, bundles: list[Path]
) -> None:
    site = installed_site
    newcomer = CryptoSigner.generate_ed25519()

    def take_over(signed: Any) -> None:
        for keyid in list(signed.roles["root"].keyids):
            signed.revoke_key(keyid, "root")
        signed.add_key(newcomer.public_key, "root")

    _resign(site.metadata("root.json"), take_over, newcomer, out=site.metadata("2.root.json"))
    site.publish(bundles[1])
    _assert_refused(site, bundles[0], "UnsignedMetadata")


# --- crashes during a fetch ---------------------------------------------------------------


def test_a_fetch_killed_between_download_and_install(
    installed_site: Site, bundles: list[Path]
) -> None:
    site = installed_site
    site.publish(bundles[1])
    kill = (
        "import os, signal, sys; from shipping.vehicle import fetch; "
        "fetch(*sys.argv[1:5], before_install=lambda p: os.kill(os.getpid(), signal.SIGKILL))"
    )
    args = [site.url, str(site.root), str(site.state), "car"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-c", kill, *args], env=env, check=False)
    assert done.returncode == -9
    assert (site.state / DOWNLOADS / BUNDLE).is_file()  # downloaded, not installed
    assert site.installed_id() == bundle_id(bundles[0])
    assert Bundle.load_installed(site.state).rtt_grid_ms == Bundle.load(bundles[0]).rtt_grid_ms
    assert site.fetch().status == "installed"
    assert site.installed_id() == bundle_id(bundles[1])


class _Crash(BaseException):
    """Stands for the process dying at a rename."""


def _renames(monkeypatch: pytest.MonkeyPatch, crash_at: int | None = None) -> list[Any]:
    """Count the fetch's renames (os.replace: its own and every atomic write's); with
    `crash_at`, the process "dies" at that one."""
    real, calls = os.replace, []

    def counted(src: Any, dst: Any) -> None:
        calls.append(dst)
        if len(calls) == crash_at:
            raise _Crash
        real(src, dst)

    monkeypatch.setattr(vehicle.os, "replace", counted)
    return calls


def test_a_crash_at_any_rename_of_the_install_leaves_a_loadable_bundle(
    tmp_path: Path, bundles: list[Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    """At each rename of an install (the records, the download into the staging folder, the
    staging folder into bundles/, the links), on a vehicle that had bundles[0]: the old or
    the new bundle loads, and the next fetch installs the new one."""
    at = 0
    while True:
        at += 1
        (tmp_path / str(at) / "repo").mkdir(parents=True)
        with serve(tmp_path / str(at) / "repo") as url:
            site = make_site(tmp_path / str(at), url)
            site.publish(bundles[0])
            site.fetch()
            site.publish(bundles[1])
            calls = _renames(monkeypatch, crash_at=at)
            try:
                site.fetch()
            except _Crash:
                pass
            else:
                break  # no rename left to crash at
            finally:
                monkeypatch.undo()
            loaded = Bundle.load_installed(site.state)
            assert loaded.bundle_id in {bundle_id(bundles[0]), bundle_id(bundles[1])}, at
            assert site.fetch().status in {"installed", "current"}
            assert site.installed_id() == bundle_id(bundles[1])
            assert Bundle.load_installed(site.state).install_note is None
    renamed = {Path(c).name for c in calls}  # the last, whole fetch's: each one crashed at once
    assert {"current", "previous", bundle_id(bundles[1]), "turbo-state.json"} <= renamed


# --- the command line ---------------------------------------------------------------------


def test_cli_init_publish_fetch_and_refusals(
    tmp_path: Path, served: str, bundles: list[Path], capsys: pytest.CaptureFixture[str]
) -> None:
    repo, keys, state = tmp_path / "repo", tmp_path / "keys", tmp_path / "vehicle"
    assert main(["repo", "init", str(repo), "--keys", str(keys), "--expires", "timestamp=1d"]) == 0
    root = repo / "metadata" / "root.json"
    assert main(["publish", str(bundles[0]), "--repo", str(repo), "--keys", str(keys),
                 "--vehicle-class", "car", "--expires", "2d"]) == 0  # fmt: skip
    fetch_args = ["fetch", "--repo", served, "--root", str(root), "--state", str(state)]
    assert main([*fetch_args, "--vehicle-class", "car"]) == 0
    assert main([*fetch_args, "--vehicle-class", "car"]) == 0
    assert "already current" in capsys.readouterr().out
    assert main([*fetch_args, "--vehicle-class", "bus"]) == 1
    err = capsys.readouterr().err
    assert "no bundle for vehicle class bus" in err and "stays in use" in err
    assert main([*fetch_args, "--vehicle-class", "../up"]) == 2
    assert main(["fetch", "--repo", "ftp://x", "--root", str(root), "--state", str(state),
                 "--vehicle-class", "car"]) == 2  # fmt: skip
    not_root = tmp_path / "not-root.json"
    not_root.write_bytes((repo / "metadata" / "timestamp.json").read_bytes())
    assert main(["fetch", "--repo", served, "--root", str(not_root), "--state",
                 str(tmp_path / "v2"), "--vehicle-class", "car"]) == 2  # fmt: skip
    assert not (tmp_path / "v2").exists()
    assert main(["repo", "resign", str(repo), "--keys", str(keys), "--expires", "1h"]) == 0
    assert main(["repo", "rotate-root", str(repo), "--keys", str(keys)]) == 0
    assert main([*fetch_args, "--vehicle-class", "car"]) == 0


def test_cli_bad_input_writes_nothing(
    site: Site, bundles: list[Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    def other_slo(members: dict[str, bytes]) -> None:
        manifest = json.loads(members["manifest.json"])
        manifest["slo_ms"]["detection"] = 999.0
        members["manifest.json"] = json.dumps(manifest).encode()

    before = sorted(p.relative_to(site.repo) for p in site.repo.rglob("*"))
    bad = rewrite(bundles[0], tmp_path / "bad.zip", other_slo)
    publish = ["publish", "--repo", str(site.repo), "--keys", str(site.keys)]
    assert main([*publish, str(bad)]) == 2
    assert main([*publish, str(bundles[0]), "--expires", "soon"]) == 2
    assert main([*publish, str(bundles[0]), "--keys", str(tmp_path / "nokeys")]) == 2
    assert sorted(p.relative_to(site.repo) for p in site.repo.rglob("*")) == before
    inside = ["repo", "init", str(tmp_path / "r2"), "--keys", str(tmp_path / "r2" / "k")]
    assert main(inside) == 2
    assert main(["repo", "init", str(site.repo), "--keys", str(tmp_path / "k3")]) == 2
    assert main(["repo", "init", str(tmp_path / "r4"), "--keys", str(tmp_path / "k4"),
                 "--threshold", "snapshot=x"]) == 2  # fmt: skip
    assert not (tmp_path / "r2").exists() and not (tmp_path / "k3").exists()
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == 6 and all(e.startswith("turbo-curves: error: ") for e in errors)


def test_init_takes_given_keys_and_thresholds(tmp_path: Path) -> None:
    given = CryptoSigner.generate_ed25519()
    pem = tmp_path / "mine.pem"
    pem.write_bytes(given.private_bytes)
    root = repository.init(
        tmp_path / "repo",
        tmp_path / "keys",
        thresholds={"snapshot": 2},
        expires={"timestamp": repository.parse_period("1h")},
        keys={"targets": [pem]},
    )
    signed = Metadata.from_file(str(root)).signed
    assert signed.roles["targets"].keyids == [given.public_key.keyid]
    assert (signed.roles["snapshot"].threshold, len(signed.roles["snapshot"].keyids)) == (2, 2)
    assert (tmp_path / "keys" / f"targets.{given.public_key.keyid}.pem").is_file()
    timestamp = Metadata.from_file(str(tmp_path / "repo" / "metadata" / "timestamp.json"))
    left = timestamp.signed.expires - datetime.now(timezone.utc)
    assert timedelta(minutes=30) < left <= timedelta(hours=1)
