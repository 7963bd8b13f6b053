"""The TUF repository vehicles fetch bundles from (docs/shipping.md).

DIR is a static folder any HTTP server can serve: `metadata/` (N.root.json, root.json,
N.targets.json, N.snapshot.json, timestamp.json: consistent snapshots, so a vehicle reading
while a publish writes sees one whole version) and `targets/` (bundles, named by their
hash). Private keys live only in KEYDIR, one PEM file per key, `ROLE.KEYID.pem` (mode 0600).
Metadata is written and signed with python-tuf's Metadata API and securesystemslib signers.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any

from cryptography.hazmat.primitives.serialization import load_pem_private_key
from securesystemslib.signer import CryptoSigner, SSlibKey
from tuf.api.metadata import (
    Metadata,
    MetaFile,
    Root,
    Signed,
    Snapshot,
    TargetFile,
    Targets,
    Timestamp,
)

from curves.bundle import Bundle
from curves.errors import CurvesInputError
from formats.atomic import atomic_output

ROLES = ("root", "targets", "snapshot", "timestamp")
DEFAULT_EXPIRES = {
    "root": timedelta(days=365),
    "targets": timedelta(days=90),
    "snapshot": timedelta(days=30),
    "timestamp": timedelta(days=7),
}
"""How long each role's metadata stays valid once signed (`repo init --expires` overrides)."""
SETTINGS = "repository.json"
"""In KEYDIR: the expiry periods chosen at init (the owner's settings, not served)."""
_PERIOD = re.compile(r"^(\d+)([smhdw])$")
_UNITS = {"s": "seconds", "m": "minutes", "h": "hours", "d": "days", "w": "weeks"}
_CLASS = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
MetadataAny = Metadata[Any]


class ShippingInputError(CurvesInputError):
    """Input the repository or vehicle commands refuse (exit 2, nothing written)."""


@dataclass(frozen=True)
class Published:
    """What `publish` added: the target's path in the repository and its custom metadata."""

    target: str
    length: int
    custom: Mapping[str, Any]


def parse_period(text: str) -> timedelta:
    """'7d', '12h', '30m', '90s', '2w' -> timedelta (a positive whole number and a unit)."""
    match = _PERIOD.match(text.strip())
    if match is None or int(match[1]) == 0:
        raise ShippingInputError(f"period {text!r} is not a positive N followed by s, m, h, d or w")
    return timedelta(**{_UNITS[match[2]]: int(match[1])})


def check_vehicle_class(name: str) -> str:
    """A vehicle class is one path segment of letters, digits, '.', '_' and '-'."""
    if not _CLASS.match(name):
        raise ShippingInputError(f"vehicle class {name!r} is not 1-64 letters, digits, . _ -")
    return name


def _now() -> datetime:
    return datetime.now(timezone.utc).replace(microsecond=0)


# --- keys ---------------------------------------------------------------------------------


def _key_file(keydir: Path, role: str, keyid: str) -> Path:
    return keydir / f"{role}.{keyid}.pem"


def _write_key(keydir: Path, role: str, signer: CryptoSigner) -> None:
    """The private key as PKCS#8 PEM, created 0600 (never readable by others, even briefly)."""
    path = _key_file(keydir, role, signer.public_key.keyid)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(signer.private_bytes)
        f.flush()
        os.fsync(f.fileno())


def _read_key(path: Path, public: SSlibKey | None = None) -> CryptoSigner:
    try:
        private = load_pem_private_key(path.read_bytes(), password=None)
        return CryptoSigner(private, public)
    except (OSError, ValueError, TypeError) as exc:
        raise ShippingInputError(f"{path}: not an unencrypted PEM private key ({exc})") from None


def _signers(keydir: Path, root: Root, role: str) -> list[CryptoSigner]:
    """The role's keys found in KEYDIR; at least its threshold of them, or nothing is signed."""
    delegation = root.roles[role]
    signers = []
    for keyid in delegation.keyids:
        path = _key_file(keydir, role, keyid)
        if path.is_file():
            key = root.keys[keyid]
            if not isinstance(key, SSlibKey):
                raise ShippingInputError(f"{role} key {keyid} is not a key this toolkit signs with")
            signers.append(_read_key(path, key))
    if len(signers) < delegation.threshold:
        raise ShippingInputError(
            f"{keydir}: {len(signers)} of the {role} role's keys, its threshold is "
            f"{delegation.threshold}"
        )
    return signers


def _sign(metadata: MetadataAny, signers: Sequence[CryptoSigner]) -> None:
    metadata.signatures.clear()
    for signer in signers:
        metadata.sign(signer, append=True)


def _check_dirs(repo: Path, keydir: Path) -> None:
    """KEYDIR must not be DIR or inside it: whatever serves DIR would serve the keys."""
    if keydir.resolve().is_relative_to(repo.resolve()):
        raise ShippingInputError(f"--keys {keydir} is inside the served folder {repo}")


# --- the repository's files ---------------------------------------------------------------


@dataclass(frozen=True)
class _State:
    """The newest signed metadata of each top-level role in DIR."""

    root: Metadata[Root]
    targets: Metadata[Targets]
    snapshot: Metadata[Snapshot]
    timestamp: Metadata[Timestamp]


def _metadata_dir(repo: Path) -> Path:
    return repo / "metadata"


def _read_state(repo: Path) -> _State:
    """Follow timestamp -> snapshot -> targets, as a vehicle does (without the signature
    checks: this is the owner's own folder)."""
    meta = _metadata_dir(repo)
    try:
        root = Metadata[Root].from_file(str(meta / "root.json"))
        timestamp = Metadata[Timestamp].from_file(str(meta / "timestamp.json"))
        snapshot = Metadata[Snapshot].from_file(
            str(meta / f"{timestamp.signed.snapshot_meta.version}.snapshot.json")
        )
        version = snapshot.signed.meta["targets.json"].version
        targets = Metadata[Targets].from_file(str(meta / f"{version}.targets.json"))
    except (OSError, ValueError, KeyError) as exc:
        raise ShippingInputError(f"{repo}: not a bundle repository ({exc})") from None
    return _State(root, targets, snapshot, timestamp)


def _write(path: Path, metadata: MetadataAny) -> None:
    with atomic_output(path) as tmp:
        tmp.write_bytes(metadata.to_bytes())


def _settings(keydir: Path) -> dict[str, timedelta]:
    try:
        stored = json.loads((keydir / SETTINGS).read_text())
        return {role: timedelta(seconds=float(s)) for role, s in stored["expires"].items()}
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise ShippingInputError(f"{keydir}: not a repository key folder ({exc})") from None


def _bump(signed: Signed, period: timedelta) -> None:
    signed.version += 1
    signed.expires = _now() + period


def _commit(
    repo: Path,
    keydir: Path,
    state: _State,
    period: timedelta | None = None,
    files: Mapping[Path, bytes] | None = None,
) -> None:
    """Bump and re-sign targets, snapshot and timestamp, then write `files` (new targets) and
    the metadata, timestamp.json last: a vehicle sees the new versions all at once or not at
    all, and nothing is written when a signature cannot be made."""
    periods = _settings(keydir)
    signers = {role: _signers(keydir, state.root.signed, role) for role in ROLES[1:]}
    meta = _metadata_dir(repo)
    targets, snapshot, timestamp = state.targets, state.snapshot, state.timestamp
    _bump(targets.signed, period or periods["targets"])
    _sign(targets, signers["targets"])
    snapshot.signed.meta["targets.json"] = MetaFile(version=targets.signed.version)
    _bump(snapshot.signed, period or periods["snapshot"])
    _sign(snapshot, signers["snapshot"])
    timestamp.signed.snapshot_meta = MetaFile(version=snapshot.signed.version)
    _bump(timestamp.signed, period or periods["timestamp"])
    _sign(timestamp, signers["timestamp"])
    for path, data in (files or {}).items():
        with atomic_output(path) as tmp:
            tmp.write_bytes(data)
    _write(meta / f"{targets.signed.version}.targets.json", targets)
    _write(meta / f"{snapshot.signed.version}.snapshot.json", snapshot)
    _write(meta / "timestamp.json", timestamp)


# --- commands -----------------------------------------------------------------------------


def init(
    repo: str | Path,
    keydir: str | Path,
    thresholds: Mapping[str, int] | None = None,
    expires: Mapping[str, timedelta] | None = None,
    keys: Mapping[str, Sequence[str | Path]] | None = None,
) -> Path:
    """A new repository in `repo` and its keys in `keydir`; returns the root.json vehicles are
    provisioned with. Each role gets max(threshold, given keys) keys: the given PEM files
    (copied into KEYDIR), then new ed25519 keys."""
    repo, keydir = Path(repo), Path(keydir)
    thresholds, expires, keys = dict(thresholds or {}), dict(expires or {}), dict(keys or {})
    _check_dirs(repo, keydir)
    for name in (*thresholds, *expires, *keys):
        if name not in ROLES:
            raise ShippingInputError(f"unknown role {name!r} (roles: {', '.join(ROLES)})")
    if any(n < 1 for n in thresholds.values()):
        raise ShippingInputError("a threshold must be at least 1")
    if (_metadata_dir(repo) / "root.json").exists():
        raise ShippingInputError(f"{repo}: already a repository")
    if (keydir / SETTINGS).exists():
        raise ShippingInputError(f"{keydir}: already holds a repository's keys")
    periods = {**DEFAULT_EXPIRES, **expires}
    signers: dict[str, list[CryptoSigner]] = {}
    for role in ROLES:
        given = [_read_key(Path(p)) for p in keys.get(role, ())]
        count = max(thresholds.get(role, 1), len(given))
        signers[role] = given + [CryptoSigner.generate_ed25519() for _ in range(count - len(given))]
    ids = [s.public_key.keyid for group in signers.values() for s in group]
    if len(set(ids)) != len(ids):
        raise ShippingInputError("one key is given for two roles (or twice): use one per role")
    now = _now()
    root = Metadata(Root(expires=now + periods["root"], consistent_snapshot=True))
    for role, group in signers.items():
        root.signed.roles[role].threshold = thresholds.get(role, 1)
        for signer in group:
            root.signed.add_key(signer.public_key, role)
    targets = Metadata(Targets(expires=now + periods["targets"]))
    snapshot = Metadata(Snapshot(expires=now + periods["snapshot"]))
    timestamp = Metadata(Timestamp(expires=now + periods["timestamp"]))
    for metadata, role in ((root, "root"), (targets, "targets"), (snapshot, "snapshot")):
        _sign(metadata, signers[role])
    _sign(timestamp, signers["timestamp"])
    if not keydir.exists():
        keydir.mkdir(mode=0o700, parents=True)  # an existing folder keeps its permissions
    for role, group in signers.items():
        for signer in group:
            _write_key(keydir, role, signer)
    settings = {"expires": {r: p.total_seconds() for r, p in periods.items()}}
    with atomic_output(keydir / SETTINGS) as tmp:
        tmp.write_text(json.dumps(settings, indent=1, sort_keys=True) + "\n")
    meta = _metadata_dir(repo)
    (repo / "targets").mkdir(parents=True, exist_ok=True)
    _write(meta / "1.root.json", root)
    _write(meta / "1.targets.json", targets)
    _write(meta / "1.snapshot.json", snapshot)
    _write(meta / "timestamp.json", timestamp)
    _write(meta / "root.json", root)
    return meta / "root.json"


def _device_classes(manifest: Mapping[str, Any]) -> dict[str, str]:
    """The profiles' device classes, where the manifest records them (`device_classes`:
    side -> class); bundles of schema 1.0 do not."""
    found = manifest.get("device_classes")
    if not isinstance(found, dict):
        return {}
    return {str(k): str(v) for k, v in found.items()}


def _custom(bundle: Bundle, vehicle_class: str, sequence: int) -> dict[str, Any]:
    grid = bundle.rtt_grid_ms
    custom: dict[str, Any] = {
        "bundle_id": bundle.bundle_id,
        "bundle_schema_version": bundle.manifest["schema_version"],
        "services": list(bundle.services),
        # Canonical JSON (what TUF signs) has no floats: the grid's ends as decimal strings.
        "rtt_grid_ms": {"first": str(grid[0]), "last": str(grid[-1]), "points": len(grid)},
        "vehicle_class": vehicle_class,
        "sequence": sequence,
        "published": _now().isoformat(),
    }
    devices = _device_classes(bundle.manifest)
    if devices:
        custom["device_classes"] = devices
    return custom


def publish(
    bundle_path: str | Path,
    repo: str | Path,
    keydir: str | Path,
    vehicle_class: str = "default",
    expires: timedelta | None = None,
) -> Published:
    """Verify the bundle (`Bundle.load` + `verify`, on a private copy of the very bytes that
    are published), add it as the newest target of its vehicle class, and re-sign targets,
    snapshot and timestamp (`expires`, when given, for all three)."""
    repo, keydir = Path(repo), Path(keydir)
    _check_dirs(repo, keydir)
    check_vehicle_class(vehicle_class)
    state = _read_state(repo)
    for role in ROLES[1:]:
        _signers(keydir, state.root.signed, role)
    try:
        data = Path(bundle_path).read_bytes()
    except OSError as exc:
        raise ShippingInputError(f"{bundle_path}: {exc.strerror or exc}") from None
    with tempfile.TemporaryDirectory() as scratch:
        copy = Path(scratch) / "bundle.zip"
        copy.write_bytes(data)
        bundle = Bundle.load(copy)
        bundle.verify()
    sequence = state.targets.signed.version + 1
    target = f"{vehicle_class}/{bundle.bundle_id}.curves.zip"
    info = TargetFile.from_data(target, data, ["sha256"])
    custom = _custom(bundle, vehicle_class, sequence)
    info.unrecognized_fields["custom"] = custom
    served = (
        repo / "targets" / vehicle_class / f"{info.hashes['sha256']}.{bundle.bundle_id}.curves.zip"
    )
    state.targets.signed.targets[target] = info
    _commit(repo, keydir, state, expires, {served: data})
    return Published(target, len(data), custom)


def resign(repo: str | Path, keydir: str | Path, expires: timedelta | None = None) -> int:
    """Re-sign targets, snapshot and timestamp with new versions and expiry dates (run before
    the timestamp expires, or vehicles refuse the repository as frozen); returns the new
    targets version."""
    repo, keydir = Path(repo), Path(keydir)
    _check_dirs(repo, keydir)
    state = _read_state(repo)
    _commit(repo, keydir, state, expires)
    return state.targets.signed.version


def rotate_root(
    repo: str | Path,
    keydir: str | Path,
    threshold: int | None = None,
    expires: timedelta | None = None,
) -> int:
    """Replace the root keys: new ed25519 keys (threshold of them, default the old threshold)
    in a new root version signed by the old keys and the new ones, so a vehicle trusting
    the old root verifies the new one and follows it. Returns the new root version."""
    repo, keydir = Path(repo), Path(keydir)
    _check_dirs(repo, keydir)
    state = _read_state(repo)
    root = state.root
    old = _signers(keydir, root.signed, "root")
    count = threshold or root.signed.roles["root"].threshold
    if count < 1:
        raise ShippingInputError("a threshold must be at least 1")
    new = [CryptoSigner.generate_ed25519() for _ in range(count)]
    for keyid in list(root.signed.roles["root"].keyids):
        root.signed.revoke_key(keyid, "root")
    for signer in new:
        root.signed.add_key(signer.public_key, "root")
    root.signed.roles["root"].threshold = count
    _bump(root.signed, expires or _settings(keydir)["root"])
    _sign(root, [*new, *old])
    for signer in new:
        _write_key(keydir, "root", signer)
    meta = _metadata_dir(repo)
    _write(meta / f"{root.signed.version}.root.json", root)
    _write(meta / "root.json", root)
    return root.signed.version
