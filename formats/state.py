"""The vehicle's state folder (docs/shipping.md, "The state folder"): its layout, the install
record of each bundle, the fetch record, and the checks of an install against the signed
targets metadata. shipping.vehicle writes the folder; curves.Bundle.load_installed checks
an install every time it loads one; formats.outputs refuses any output inside the folder.

    turbo-state.json      the fetch record: marks the folder, lists what fetch wrote
    tuf/                  tuf.ngclient's trusted metadata (root history, timestamp, ...)
    bundles/ID/           one installed bundle: bundle.curves.zip and target.json
    current -> bundles/ID the bundle in use (a symlink, swapped by an atomic rename)
    previous -> bundles/ID the one it replaced
    downloads/            a download in progress (only while a fetch runs, or after a crash)
    quarantine/           what fetch found in its way and moved aside, never deleted

Records are small JSON files read with a size limit; anything malformed, or a link that
leaves the folder, is a one-line FormatError.
"""

from __future__ import annotations

import json
import os
import re
import stat
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeGuard

from formats.digest import file_sha256
from formats.documents import load_json
from formats.errors import FormatError
from formats.files import read_limited

BUNDLE = "bundle.curves.zip"
TARGET = "target.json"
"""In bundles/ID/: the installed bundle and its install record."""
LINKS = ("current", "previous")
RECORD = "turbo-state.json"
TUF = "tuf"
BUNDLES = "bundles"
DOWNLOADS = "downloads"
QUARANTINE = "quarantine"
KIND = "turbo-vehicle-state"
SCHEMA_VERSION = "1.0.0"
RECORD_MAX_BYTES = 1 << 20
"""The most a fetch record or an install record may hold (they are a few hundred bytes)."""
TARGETS_MAX_BYTES = 5_000_000
"""The most tuf/targets.json may hold: tuf.ngclient's own limit for targets metadata
(UpdaterConfig.targets_max_length), so whatever ngclient stored is read."""
SHA256_HEX = re.compile(r"[0-9a-f]{64}")
"""A SHA-256 in hex: a file's digest, and a bundle ID (the folder name under bundles/)."""


@dataclass(frozen=True)
class InstallRecord:
    """What fetch installed in one bundle folder (its target.json): the target's path in the
    repository, its signed length and SHA-256 (None in a record written before records
    carried them: the signed metadata then says alone), and its custom metadata."""

    target: str
    length: int | None
    sha256: str | None
    custom: Mapping[str, Any]

    @property
    def bundle_id(self) -> str:
        return str(self.custom["bundle_id"])

    @property
    def sequence(self) -> int:
        return int(self.custom["sequence"])

    def to_json(self) -> str:
        record = {
            "target": self.target,
            "length": self.length,
            "hashes": {"sha256": self.sha256},
            "custom": dict(self.custom),
        }
        return json.dumps(record, indent=1, sort_keys=True) + "\n"


def read_json(path: Path, limit: int) -> dict[str, Any]:
    """A JSON object from a regular file of at most `limit` bytes (not a link: the state
    folder holds no links but `current` and `previous`)."""
    found = load_json(read_limited(path, limit, follow_links=False), str(path))
    if not isinstance(found, dict):
        raise FormatError(f"{path}: a JSON {type(found).__name__}, not an object")
    return found


def _int(value: object) -> TypeGuard[int]:
    return isinstance(value, int) and not isinstance(value, bool)


def read_install_record(folder: Path) -> InstallRecord:
    """The install record of a bundle folder, its types checked."""
    path = folder / TARGET
    found = read_json(path, RECORD_MAX_BYTES)
    target, custom = found.get("target"), found.get("custom")
    length, hashes = found.get("length"), found.get("hashes", {})
    sha256 = hashes.get("sha256") if isinstance(hashes, dict) else False
    if not (
        isinstance(target, str)
        and isinstance(custom, dict)
        and isinstance(custom.get("bundle_id"), str)
        and SHA256_HEX.fullmatch(custom["bundle_id"])
        and _int(custom.get("sequence"))
        and (length is None or (_int(length) and length >= 0))
        and (sha256 is None or (isinstance(sha256, str) and SHA256_HEX.fullmatch(sha256)))
    ):
        raise FormatError(f"{path}: not an install record (target, length, hashes, custom)")
    return InstallRecord(target, length, sha256, custom)


def installed_folder(state: Path, link: str) -> Path:
    """The bundle folder `link` (current or previous) names: `bundles/ID` inside the state
    folder, a real folder; anything else is refused."""
    path = state / link
    try:
        value = os.readlink(path)
    except FileNotFoundError:
        raise FormatError(f"{path}: nothing installed") from None
    except OSError:
        raise FormatError(f"{path}: not a link fetch made (a {_kind(path)})") from None
    name = value.removeprefix(f"{BUNDLES}/")
    if value != f"{BUNDLES}/{name}" or not SHA256_HEX.fullmatch(name):
        raise FormatError(f"{path} points outside the state folder's bundles ({value!r})")
    folder = state / BUNDLES / name
    for part in (state / BUNDLES, folder):
        if part.is_symlink() or not part.is_dir():
            raise FormatError(f"{part}: not a bundle folder fetch made (a {_kind(part)})")
    return folder


def _kind(path: Path) -> str:
    try:
        mode = os.lstat(path).st_mode
    except OSError:
        return "missing path"
    return "link" if stat.S_ISLNK(mode) else "folder" if stat.S_ISDIR(mode) else "file"


@dataclass(frozen=True)
class SignedTarget:
    """A target as the signed targets metadata lists it."""

    length: int
    sha256: str
    bundle_id: object


def signed_target(state: Path, target: str) -> SignedTarget:
    """The target's entry in tuf/targets.json: the targets metadata tuf.ngclient verified
    (signatures, threshold, version, expiry) when the last fetch stored it."""
    path = state / TUF / "targets.json"
    signed = read_json(path, TARGETS_MAX_BYTES).get("signed")
    targets = signed.get("targets") if isinstance(signed, dict) else None
    info = targets.get(target) if isinstance(targets, dict) else None
    if not isinstance(info, dict):
        raise FormatError(f"{path}: does not list target {target!r}")
    length, hashes, custom = info.get("length"), info.get("hashes"), info.get("custom")
    sha256 = hashes.get("sha256") if isinstance(hashes, dict) else None
    if not (_int(length) and isinstance(sha256, str) and isinstance(custom, dict)):
        raise FormatError(f"{path}: target {target!r} has no length, SHA-256 and custom")
    return SignedTarget(length, sha256, custom.get("bundle_id"))


def check_file(file: Path, length: int, sha256: str) -> None:
    """FormatError unless `file` is a regular file of that length and SHA-256."""
    try:
        info = os.lstat(file)
    except OSError:
        raise FormatError(f"{file}: missing") from None
    if not stat.S_ISREG(info.st_mode):
        raise FormatError(f"{file}: not a regular file (a {_kind(file)})")
    if info.st_size != length:
        raise FormatError(f"{file}: {info.st_size} bytes, the signed length is {length}")
    if file_sha256(file) != sha256:
        raise FormatError(f"{file}: SHA-256 differs from the signed one")


def check_install(state: Path, link: str) -> tuple[Path, InstallRecord]:
    """The bundle file `link` installs and its record, after checking that the file is what
    the signed targets metadata says (length and SHA-256, every call) and that the record
    agrees with it. FormatError names the first thing that does not hold."""
    folder = installed_folder(state, link)
    record = read_install_record(folder)
    if record.bundle_id != folder.name:
        raise FormatError(f"{folder / TARGET}: records bundle {record.bundle_id[:16]}")
    signed = signed_target(state, record.target)
    if (
        record.length not in (None, signed.length)
        or record.sha256 not in (None, signed.sha256)
        or record.bundle_id != signed.bundle_id
    ):
        raise FormatError(
            f"{folder / TARGET}: disagrees with the signed metadata of {record.target}"
        )
    check_file(folder / BUNDLE, signed.length, signed.sha256)
    return folder / BUNDLE, record


# --- the fetch record ---------------------------------------------------------------------


def read_fetch_record(state: Path) -> frozenset[str]:
    """The paths (relative to the state folder) the record lists as written by fetch: what
    fetch may remove or replace. An absent record lists nothing."""
    path = state / RECORD
    if not os.path.lexists(path):
        return frozenset()
    found = read_json(path, RECORD_MAX_BYTES)
    written = found.get("written")
    if (
        found.get("kind") != KIND
        or not isinstance(written, list)
        or not all(isinstance(p, str) and _relative(p) for p in written)
    ):
        raise FormatError(f"{path}: not a fetch record ({KIND}, written: [paths])")
    return frozenset(written)


def _relative(path: str) -> bool:
    parts = path.split("/")
    return all(p not in ("", ".", "..") for p in parts) and "\0" not in path


def fetch_record_json(written: Iterable[str]) -> str:
    record = {"kind": KIND, "schema_version": SCHEMA_VERSION, "written": sorted(written)}
    return json.dumps(record, indent=1) + "\n"


def state_folder_of(path: str | Path) -> Path | None:
    """The vehicle state folder `path` lies in (or is), recognised by its fetch record; None
    outside one."""
    resolved = Path(path).resolve()
    for folder in (resolved, *resolved.parents):
        if os.path.lexists(folder / RECORD):
            return folder
    return None


def refuse_state_folder(output: str | Path) -> None:
    """FormatError if `output` would be written inside a vehicle state folder."""
    folder = state_folder_of(output)
    if folder is not None:
        raise FormatError(
            f"{output}: inside the vehicle state folder {folder} (only turbo-curves fetch "
            "writes there); refusing to write it"
        )
