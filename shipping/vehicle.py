"""The vehicle side: fetch the newest bundle of its class with `tuf.ngclient`, check it, and
install it A/B so that a crash at any moment leaves a loadable bundle (docs/shipping.md).

The state folder's layout and records are formats.state's. A fetch holds the folder's lock
from start to end (a second fetch waits, within its own deadline), contacts the repository
before it removes anything, and removes only what the fetch record lists as written by
fetch: anything else in its way is moved to quarantine/ and reported. A bundle directory is
complete and fsynced before any link points to it, and each link is replaced by rename(2),
so `current` names a whole verified bundle before, during and after a fetch.

"Already current" means the installed `current` is, byte for byte, what the freshly
verified targets metadata signs (length and SHA-256) with a record that agrees: an install
that was overwritten, bit-flipped, relinked or whose record was edited is reinstalled.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import shutil
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Literal
from urllib.parse import urlsplit

from tuf.api import exceptions
from tuf.api.metadata import Metadata, Root, TargetFile, Targets
from tuf.ngclient import Updater

from curves.bundle import Bundle
from curves.errors import BundleError
from curves.installed import Installed, choose_installed
from formats.atomic import atomic_output
from formats.bundle import bundle_id
from formats.errors import FormatError
from formats.files import read_limited
from formats.outputs import output_lock
from formats.state import (
    BUNDLE,
    BUNDLES,
    DOWNLOADS,
    LINKS,
    QUARANTINE,
    RECORD,
    SHA256_HEX,
    TARGET,
    TUF,
    InstallRecord,
    check_file,
    check_install,
    fetch_record_json,
    read_fetch_record,
    read_install_record,
)
from shipping.fetcher import DeadlineFetcher
from shipping.repository import MAX_LENGTH, ShippingInputError, check_vehicle_class

_TEMPORARY = re.compile(rf"{DOWNLOADS}|\.\w+\.tmp|{BUNDLES}/\.[0-9a-f]{{64}}\.tmp")
"""What fetch writes only while it runs: the download, new links, a bundle being staged."""
DEFAULT_TIMEOUT_S = 300.0
"""`fetch --timeout`: the whole fetch (waiting for another fetch's lock included) ends within
it; each request also waits at most shipping.fetcher.REQUEST_TIMEOUT_S for data."""


class FetchRefused(Exception):
    """The repository could not be reached in time or did not verify: the installed bundle
    stays."""


@dataclass(frozen=True)
class Fetched:
    """The outcome of a fetch that succeeded: `installed` a bundle, or it was `current`.

    `repaired` says why the installed `current` did not count as current (damaged or
    changed since its install) when the fetch replaced it; `quarantined` lists (path, where
    it went) for each thing in the fetch's way that it did not write."""

    status: Literal["installed", "current"]
    target: str
    custom: Mapping[str, Any]
    seconds: float
    repaired: str | None = None
    quarantined: tuple[tuple[str, str], ...] = ()


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def installed(state_dir: str | Path, link: str = "current") -> InstallRecord | None:
    """The record of the bundle `link` installs when its file is what the signed metadata
    says (formats.state.check_install); None when there is none or it fails a check."""
    try:
        return check_install(Path(state_dir), link)[1]
    except FormatError:
        return None


def in_use(state_dir: str | Path) -> Installed | None:
    """The install `Bundle.load_installed` would use (curves.installed): what stays in use
    when a fetch is refused or interrupted; None when none can be used."""
    try:
        return choose_installed(state_dir)
    except BundleError:
        return None


class _Folder:
    """The state folder while a fetch holds its lock: the fetch record (what fetch wrote),
    and the one way anything there is removed or replaced (`clear`)."""

    def __init__(self, state: Path) -> None:
        self.state = state
        self.moved: list[tuple[str, str]] = []
        self.new_record = not os.path.lexists(state / RECORD)
        try:
            self.owned = set(read_fetch_record(state))
        except FormatError:  # nothing is provably fetch's: move the record aside, start anew
            self.owned = set()
            self._quarantine(RECORD)
        if not os.path.lexists(state / RECORD):
            self._write()  # the folder is marked as a vehicle's from now on

    def _write(self) -> None:
        with atomic_output(self.state / RECORD) as tmp:
            tmp.write_text(fetch_record_json(self.owned))

    def claim(self, *paths: str) -> None:
        """Record `paths` as fetch's before they are written (a crash in between leaves a
        listed path that does not exist: harmless)."""
        if not set(paths) <= self.owned:
            self.owned |= set(paths)
            self._write()

    def release(self, *paths: str) -> None:
        """Drop `paths`, and what the record lists under them, once they are gone."""
        gone = {p for p in self.owned if p in paths or p.startswith(tuple(f"{q}/" for q in paths))}
        if gone:
            self.owned -= gone
            self._write()

    def folder(self, rel: str, create: bool = True) -> None:
        """Make `rel` a real folder (or absent, unless `create`): anything else there, a
        link to a folder elsewhere too, is moved aside first."""
        path = self.state / rel
        if os.path.lexists(path) and (path.is_symlink() or not path.is_dir()):
            self._quarantine(rel)
        if create:
            path.mkdir(exist_ok=True)

    def link(self, rel: str) -> None:
        """Make way for fetch's link `rel`: anything there but a link the record lists (a
        folder, a file, a link made by hand) is moved aside."""
        path = self.state / rel
        if os.path.lexists(path) and (rel not in self.owned or not path.is_symlink()):
            self._quarantine(rel)

    def _quarantine(self, rel: str) -> None:
        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S.%fZ")
        where = self.state / QUARANTINE / stamp / rel
        where.parent.mkdir(parents=True, exist_ok=True)
        os.rename(self.state / rel, where)
        self.moved.append((str(self.state / rel), str(where)))

    def _fetchs(self, rel: str) -> bool:
        """Whether the record lists `rel` and, for a folder, everything in it."""
        path = self.state / rel
        if rel not in self.owned:
            return False
        if path.is_symlink() or not path.is_dir():
            return True
        return all(self._fetchs(f"{rel}/{entry}") for entry in os.listdir(path))

    def clear(self, rel: str) -> None:
        """Make `rel` absent: removed when the record lists it and all it holds, else moved
        to quarantine/ whole."""
        path = self.state / rel
        if not os.path.lexists(path):
            self.release(rel)
        elif not self._fetchs(rel):
            self._quarantine(rel)
        elif path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
            self.release(rel)
        else:
            path.unlink()
            self.release(rel)

    def temporaries(self) -> list[str]:
        """Listed paths that only an unfinished fetch leaves behind (a crash's)."""
        return sorted(p for p in self.owned if _TEMPORARY.fullmatch(p))


def _swap(folder: _Folder, link: str, target: str) -> None:
    """Point `link` at `target` by renaming a new symlink over it (atomic on POSIX)."""
    tmp = f".{link}.tmp"
    folder.clear(tmp)
    folder.link(link)
    folder.claim(tmp, link)
    (folder.state / tmp).symlink_to(target)
    os.replace(folder.state / tmp, folder.state / link)
    folder.release(tmp)


def _intact(folder: _Folder, name: str, info: TargetFile) -> bool:
    """Whether bundles/NAME is fetch's, its file the signed target and its record agrees."""
    path = folder.state / BUNDLES / name
    if f"{BUNDLES}/{name}" not in folder.owned or path.is_symlink():
        return False
    try:
        record = read_install_record(path)
        check_file(path / BUNDLE, info.length, info.hashes["sha256"])
    except FormatError:
        return False
    return record.target == info.path and record.sha256 in (None, info.hashes["sha256"])


def _record(info: TargetFile, custom: Mapping[str, Any]) -> InstallRecord:
    return InstallRecord(info.path, info.length, info.hashes["sha256"], dict(custom))


def _current(state: Path, info: TargetFile) -> tuple[bool, str | None]:
    """Whether `current` installs exactly the signed target `info` (checked against the
    metadata ngclient has just verified and stored), and why not when it is damaged."""
    try:
        record = check_install(state, "current")[1]
    except FormatError as exc:
        return False, str(exc) if os.path.lexists(state / "current") else None
    return record.target == info.path, None


def _stage(folder: _Folder, download: Path, record: InstallRecord) -> None:
    """bundles/ID := a new folder with the download and its record, written and fsynced
    under a temporary name first."""
    name = record.bundle_id
    stage, final = f"{BUNDLES}/.{name}.tmp", f"{BUNDLES}/{name}"
    folder.claim(BUNDLES, stage, f"{stage}/{BUNDLE}", f"{stage}/{TARGET}")
    folder.clear(stage)
    folder.folder(BUNDLES)
    path = folder.state / stage
    path.mkdir()
    os.replace(download, path / BUNDLE)
    (path / TARGET).write_text(record.to_json())
    for file in (path / BUNDLE, path / TARGET):
        with open(file, "rb") as f:
            os.fsync(f.fileno())
    _fsync_dir(path)
    folder.clear(final)  # a damaged folder of that bundle (moved aside if not fetch's)
    folder.claim(final, f"{final}/{BUNDLE}", f"{final}/{TARGET}")
    os.replace(path, folder.state / final)
    folder.release(stage)
    _fsync_dir(folder.state / BUNDLES)


def _install(folder: _Folder, name: str) -> None:
    """current := bundles/NAME, previous := the install it replaces (when that one passed
    its checks); then drop the bundle folders fetch wrote that neither names."""
    state = folder.state
    try:
        old: str | None = check_install(state, "current")[1].bundle_id
    except FormatError:
        old = None
    if old is not None and old != name:
        _swap(folder, "previous", f"{BUNDLES}/{old}")
    _swap(folder, "current", f"{BUNDLES}/{name}")
    _fsync_dir(state)
    keep = {os.readlink(state / link) for link in LINKS if (state / link).is_symlink()}
    for entry in sorted(os.listdir(state / BUNDLES)):
        rel = f"{BUNDLES}/{entry}"
        if rel not in keep and rel in folder.owned:
            folder.clear(rel)


def _newest(metadata_dir: Path, vehicle_class: str) -> tuple[str, dict[str, Any]] | None:
    """The target of the vehicle class with the highest sequence, from the targets metadata
    ngclient has just verified and stored (only used to list; the chosen target's record is
    taken again from the updater)."""
    targets = Metadata[Targets].from_file(str(metadata_dir / "targets.json")).signed.targets
    ours = [
        (info.custom["sequence"], path, dict(info.custom))
        for path, info in targets.items()
        if isinstance(info.custom, dict)
        and info.custom.get("vehicle_class") == vehicle_class
        and isinstance(info.custom.get("sequence"), int)
    ]
    if not ours:
        return None
    _, path, custom = max(ours)
    return path, custom


def _check_url(url: str) -> None:
    """An http(s) URL with a host and, if any, a port in range."""
    try:
        parts = urlsplit(url)
        parts.port  # noqa: B018 (raises ValueError when out of range)
    except ValueError as exc:
        raise ShippingInputError(f"--repo {url!r}: {exc}") from None
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise ShippingInputError(f"--repo {url!r} is not an http(s) URL with a host")


def _trusted_root(root: str | Path) -> bytes:
    try:
        trusted = read_limited(root, MAX_LENGTH["root"])
        anchor = Metadata[Root].from_bytes(trusted)
        if not isinstance(anchor.signed, Root):
            raise ValueError(f"a {anchor.signed.type} file")
        anchor.signed.verify_delegate(Root.type, anchor.signed_bytes, anchor.signatures)
    except (ValueError, RecursionError, exceptions.RepositoryError) as exc:
        raise ShippingInputError(f"{root}: not a trusted TUF root ({exc})") from None
    return trusted


def fetch(
    repo_url: str,
    root: str | Path,
    state_dir: str | Path,
    vehicle_class: str,
    before_install: Callable[[Path], None] | None = None,
    timeout_s: float = DEFAULT_TIMEOUT_S,
) -> Fetched:
    """Refresh the repository's metadata, download the newest bundle of `vehicle_class`
    (ngclient checks its length and hash), check it (`Bundle.load` + `verify`, and its
    bundle ID), and install it, all within `timeout_s` seconds. Raises FetchRefused, leaving
    the installed bundle as it was, when the repository is unreachable, too slow, or anything
    fails to verify; a fetch that installs nothing leaves no new folder behind.
    `before_install` is called with the checked download just before the swap (tests crash
    the process there).
    """
    start = time.monotonic()
    check_vehicle_class(vehicle_class)
    _check_url(repo_url)
    if not (isinstance(timeout_s, (int, float)) and math.isfinite(timeout_s) and timeout_s > 0):
        raise ShippingInputError(f"--timeout {timeout_s!r} is not a positive number of seconds")
    trusted = _trusted_root(root)
    state = Path(state_dir)
    if os.path.lexists(state) and not state.is_dir():
        raise ShippingInputError(f"--state {state}: not a folder")
    deadline = start + timeout_s
    with contextlib.ExitStack() as held:
        try:
            wait = max(0.0, deadline - time.monotonic())
            held.enter_context(output_lock(state / RECORD, wait_s=wait))
        except FormatError:
            raise FetchRefused(
                f"another fetch into {state} is still running at the {timeout_s:g} s "
                "deadline (--timeout)"
            ) from None
        return _fetch(repo_url, trusted, state, vehicle_class, before_install, start, deadline)


def _fetch(
    repo_url: str,
    trusted: bytes,
    state: Path,
    vehicle_class: str,
    before_install: Callable[[Path], None] | None,
    start: float,
    deadline: float,
) -> Fetched:
    folder = _Folder(state)
    new_tuf = not os.path.lexists(state / TUF)
    installing = downloading = False
    try:
        metadata_dir = state / TUF
        folder.folder(TUF)
        base = repo_url.rstrip("/")
        updater = Updater(
            str(metadata_dir),
            f"{base}/metadata/",
            None,
            f"{base}/targets/",
            fetcher=DeadlineFetcher(base, deadline, deadline - start),
            bootstrap=trusted,
        )
        try:
            updater.refresh()
            newest = _newest(metadata_dir, vehicle_class)
            if newest is None:
                raise FetchRefused(
                    f"the repository has no bundle for vehicle class {vehicle_class}"
                )
            path, custom = newest
            info = updater.get_targetinfo(path)
            if info is None or info.custom != custom:
                raise FetchRefused(f"target {path} is not in the verified targets metadata")
            name = str(custom.get("bundle_id"))
            if not SHA256_HEX.fullmatch(name):
                raise FetchRefused(f"target {path}: its signed bundle_id is not a SHA-256")
            folder.folder(BUNDLES, create=False)  # nothing below is reached through a link
            for rel in folder.temporaries():  # the repository answered: a crash's leftovers go
                folder.clear(rel)
            current, repaired = _current(state, info)
            if current:
                return _done(folder, "current", path, custom, start)
            reuse = _intact(folder, name, info)
            if not reuse:
                folder.clear(DOWNLOADS)
                folder.claim(DOWNLOADS, f"{DOWNLOADS}/{BUNDLE}")
                downloading = True
                download = Path(updater.download_target(info, str(state / DOWNLOADS / BUNDLE)))
        except (exceptions.RepositoryError, exceptions.DownloadError) as exc:
            raise FetchRefused(_reason(repo_url, exc)) from None
        if not reuse:
            try:
                Bundle.load(download).verify()
                if bundle_id(download) != name:
                    raise BundleError(f"bundle ID is not the {name} signed for it")
            except BundleError as exc:
                raise FetchRefused(f"target {path} fails the bundle's own checks: {exc}") from None
            if before_install is not None:
                before_install(download)
            installing = True
            _stage(folder, download, _record(info, custom))
        else:  # the signed bytes are there (e.g. the install `previous` names): relink
            installing = True
            with atomic_output(state / BUNDLES / name / TARGET) as tmp:
                tmp.write_text(_record(info, custom).to_json())
        _install(folder, name)
        return _done(folder, "installed", path, custom, start, repaired)
    finally:
        if downloading:
            folder.clear(DOWNLOADS)
        if not installing and new_tuf:  # a first fetch that installed nothing: no trace
            shutil.rmtree(state / TUF, ignore_errors=True)
            if folder.new_record and not folder.moved:
                with contextlib.suppress(FileNotFoundError):
                    (state / RECORD).unlink()


def _done(
    folder: _Folder,
    status: Literal["installed", "current"],
    path: str,
    custom: Mapping[str, Any],
    start: float,
    repaired: str | None = None,
) -> Fetched:
    seconds = time.monotonic() - start
    return Fetched(status, path, custom, seconds, repaired, tuple(folder.moved))


def _reason(repo_url: str, exc: Exception) -> str:
    """What ngclient's error says, with the download error it wraps."""
    reason = str(exc)
    cause = exc.__cause__
    if isinstance(cause, exceptions.DownloadError) and str(cause) not in reason:
        reason = f"{reason}: {cause}" if reason else str(cause)
    return f"repository {repo_url}: {type(exc).__name__}: {reason or 'no answer'}"
