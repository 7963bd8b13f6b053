"""The vehicle side: fetch the newest bundle of its class with `tuf.ngclient`, check it, and
install it A/B so that a crash at any moment leaves a loadable bundle (docs/shipping.md).

The state folder:

    tuf/                  ngclient's trusted metadata (root history, timestamp, ...)
    bundles/ID/           one installed bundle: bundle.curves.zip and target.json
    current -> bundles/ID the bundle in use (a symlink, swapped by an atomic rename)
    previous -> bundles/ID the one it replaced
    downloads/            a download in progress (cleared by the next fetch)

A bundle directory is complete and fsynced before any link points to it, and each link is
replaced by rename(2), so `current` names a whole verified bundle before, during and after
a fetch, whatever interrupts it.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from tuf.api import exceptions
from tuf.api.metadata import Metadata, Root, Targets
from tuf.ngclient import Updater

from curves.bundle import INSTALLED_BUNDLE as BUNDLE
from curves.bundle import Bundle
from curves.errors import BundleError
from formats.bundle import bundle_id
from shipping.repository import ShippingInputError, check_vehicle_class

TARGET = "target.json"


class FetchRefused(Exception):
    """The repository could not be reached or did not verify: the installed bundle stays."""


@dataclass(frozen=True)
class Fetched:
    """The outcome of a fetch that succeeded: `installed` a new bundle or it was `current`."""

    status: Literal["installed", "current"]
    target: str
    custom: Mapping[str, Any]
    seconds: float


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def installed(state_dir: str | Path, link: str = "current") -> dict[str, Any] | None:
    """The target record (path, custom metadata) of the installed bundle, `current` or
    `previous`; None when there is none."""
    try:
        found = json.loads((Path(state_dir) / link / TARGET).read_text())
    except (OSError, ValueError):
        return None
    return found if isinstance(found, dict) else None


def _swap(state: Path, link: str, target: str) -> None:
    """Point `link` at `target` by renaming a new symlink over it (atomic on POSIX)."""
    tmp = state / f".{link}.tmp"
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    tmp.symlink_to(target)
    os.replace(tmp, state / link)


def _install(state: Path, download: Path, target: str, custom: Mapping[str, Any]) -> None:
    """current := the new bundle, previous := the one it replaces; then drop the others."""
    bundles = state / "bundles"
    bundles.mkdir(exist_ok=True)
    name = str(custom["bundle_id"])
    final = bundles / name
    if not final.is_dir():
        stage = bundles / f".{name}.tmp"
        shutil.rmtree(stage, ignore_errors=True)
        stage.mkdir()
        os.replace(download, stage / BUNDLE)
        record = json.dumps({"target": target, "custom": dict(custom)}, indent=1, sort_keys=True)
        (stage / TARGET).write_text(record + "\n")
        for file in (stage / BUNDLE, stage / TARGET):
            with open(file, "rb") as f:
                os.fsync(f.fileno())
        _fsync_dir(stage)
        os.replace(stage, final)
        _fsync_dir(bundles)
    current = state / "current"
    if current.is_symlink() and os.readlink(current) != f"bundles/{name}":
        _swap(state, "previous", os.readlink(current))
    _swap(state, "current", f"bundles/{name}")
    _fsync_dir(state)
    keep = {
        os.readlink(state / link) for link in ("current", "previous") if (state / link).is_symlink()
    }
    for entry in bundles.iterdir():
        if f"bundles/{entry.name}" not in keep:
            shutil.rmtree(entry, ignore_errors=True)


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


def fetch(
    repo_url: str,
    root: str | Path,
    state_dir: str | Path,
    vehicle_class: str,
    before_install: Callable[[Path], None] | None = None,
) -> Fetched:
    """Refresh the repository's metadata, download the newest bundle of `vehicle_class`
    (ngclient checks its length and hash), check it (`Bundle.load` + `verify`, and its
    bundle ID), and install it. Raises FetchRefused, leaving the installed bundle as it was,
    when the repository is unreachable or anything fails to verify. `before_install` is
    called with the checked download just before the swap (tests crash the process there).
    """
    start = time.perf_counter()
    check_vehicle_class(vehicle_class)
    if not repo_url.startswith(("http://", "https://")):
        raise ShippingInputError(f"--repo {repo_url!r} is not an http(s) URL")
    try:
        trusted = Path(root).read_bytes()
        anchor = Metadata[Root].from_bytes(trusted)
        if not isinstance(anchor.signed, Root):
            raise ValueError(f"a {anchor.signed.type} file")
        anchor.signed.verify_delegate(Root.type, anchor.signed_bytes, anchor.signatures)
    except (OSError, ValueError, exceptions.RepositoryError) as exc:
        raise ShippingInputError(f"{root}: not a trusted TUF root ({exc})") from None
    state = Path(state_dir)
    metadata_dir, downloads = state / "tuf", state / "downloads"
    metadata_dir.mkdir(parents=True, exist_ok=True)
    shutil.rmtree(downloads, ignore_errors=True)
    downloads.mkdir()
    base = repo_url.rstrip("/")
    updater = Updater(
        str(metadata_dir),
        f"{base}/metadata/",
        str(downloads),
        f"{base}/targets/",
        bootstrap=trusted,
    )
    try:
        updater.refresh()
        newest = _newest(metadata_dir, vehicle_class)
        if newest is None:
            raise FetchRefused(f"the repository has no bundle for vehicle class {vehicle_class}")
        path, custom = newest
        info = updater.get_targetinfo(path)
        if info is None or info.custom != custom:
            raise FetchRefused(f"target {path} is not in the verified targets metadata")
        installed_now = installed(state)
        if installed_now is not None and installed_now["custom"].get("bundle_id") == (
            custom.get("bundle_id")
        ):
            return Fetched("current", path, custom, time.perf_counter() - start)
        download = Path(updater.download_target(info, str(downloads / BUNDLE)))
    except (exceptions.RepositoryError, exceptions.DownloadError) as exc:
        reason = str(exc) or str(exc.__cause__ or "no answer")
        raise FetchRefused(f"repository {repo_url}: {type(exc).__name__}: {reason}") from None
    try:
        Bundle.load(download).verify()
        if bundle_id(download) != custom.get("bundle_id"):
            raise BundleError(f"bundle ID is not the {custom.get('bundle_id')} signed for it")
    except BundleError as exc:
        raise FetchRefused(f"target {path} fails the bundle's own checks: {exc}") from None
    if before_install is not None:
        before_install(download)
    _install(state, download, path, custom)
    return Fetched("installed", path, custom, time.perf_counter() - start)
