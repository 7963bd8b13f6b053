"""The TUF repository vehicles fetch bundles from (docs/shipping.md).

DIR is a static folder any HTTP server can serve: `metadata/` (N.root.json, root.json,
N.targets.json, N.snapshot.json, timestamp.json: consistent snapshots, so a vehicle reading
while a publish writes sees one whole version) and `targets/` (bundles, named by their
hash). Private keys live only in KEYDIR, one PEM file per key, `ROLE.KEYID.pem` (mode 0600).
Metadata is written and signed with python-tuf's Metadata API and securesystemslib signers.

Every command that writes (init, publish, resign, rotate-root) holds the repository's lock
(`DIR/.metadata.lock`, formats.outputs.output_lock) from reading the metadata to writing it;
a second one waits up to LOCK_WAIT_S, then is refused. Each writes its files in an order
that ends with one commit point (the file vehicles or the next command read first) and,
failing or interrupted before it, removes what it wrote: the repository is as it was.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any

from cryptography.hazmat.primitives.serialization import load_pem_private_key
from securesystemslib.signer import CryptoSigner, SSlibKey
from tuf.api.exceptions import RepositoryError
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
from curves.errors import BundleError, CurvesInputError
from formats.atomic import atomic_output
from formats.bundle import MAX_BUNDLE_BYTES
from formats.documents import load_json
from formats.files import read_limited
from formats.outputs import output_lock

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
_ROOT_FILE = re.compile(r"([1-9][0-9]{0,18})\.root\.json")
MetadataAny = Metadata[Any]
KEY_MAX_BYTES = 1 << 16
"""The most a private key's PEM file (or KEYDIR's settings) may hold (an ed25519 key's is
about 120 bytes)."""
MAX_PERIOD = timedelta(days=36_525)
"""The longest expiry period: a century."""
LOCK_WAIT_S = 60.0
"""How long a repository command waits for another one's lock before it is refused."""
MAX_LENGTH = {"root": 512_000, "timestamp": 16_384, "snapshot": 2_000_000, "targets": 5_000_000}
"""The most bytes each role's metadata may hold: what tuf.ngclient accepts (UpdaterConfig),
so a repository never grows metadata its vehicles would refuse."""


class ShippingInputError(CurvesInputError):
    """Input the repository or vehicle commands refuse (exit 2, nothing written)."""


class Interrupted(KeyboardInterrupt):
    """Ctrl-C (or SIGTERM, raised as the same) during a repository command's writes; its
    message says what the repository holds now."""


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
    try:
        period = timedelta(**{_UNITS[match[2]]: int(match[1])})
    except OverflowError:
        period = MAX_PERIOD * 2
    if period > MAX_PERIOD:
        raise ShippingInputError(f"period {text!r} is longer than a century")
    return period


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


class _Writes:
    """The files (and folders) a command has created so far, so that a failure or an
    interrupt before its commit point removes them again."""

    def __init__(self) -> None:
        self.created: list[Path] = []

    def folder(self, path: Path, mode: int = 0o777) -> None:
        """Create `path` and its missing parents (an existing folder keeps its mode)."""
        missing = [p for p in (path, *path.parents) if not os.path.lexists(p)]
        path.mkdir(mode=mode, parents=True, exist_ok=True)
        self.created += reversed(missing)

    def write(self, path: Path, data: bytes) -> None:
        """Write `path` atomically, remembered when it is new."""
        new = not os.path.lexists(path)
        self.folder(path.parent)
        with atomic_output(path) as tmp:
            tmp.write_bytes(data)
        if new:
            self.created.append(path)

    def key(self, keydir: Path, role: str, signer: CryptoSigner) -> None:
        """The private key as PKCS#8 PEM, created 0600 (never readable by others, even
        briefly)."""
        path = _key_file(keydir, role, signer.public_key.keyid)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        self.created.append(path)
        with os.fdopen(fd, "wb") as f:
            f.write(signer.private_bytes)
            f.flush()
            os.fsync(f.fileno())

    def undo(self) -> None:
        for path in reversed(self.created):
            with contextlib.suppress(OSError):  # a folder something else was written into
                if path.is_dir() and not path.is_symlink():
                    path.rmdir()
                else:
                    path.unlink()
        self.created.clear()

    @contextlib.contextmanager
    def until(
        self,
        commit: Path,
        data: bytes,
        done: str,
        undone: str,
        after: Mapping[Path, bytes] | None = None,
    ) -> Iterator[None]:
        """Run the block, which writes `data` to `commit` (the commit point) and then `after`;
        on any exception before `commit` holds `data`, undo every write, else finish `after`.
        An interrupt becomes Interrupted saying `done` (the commit happened) or `undone`."""
        try:
            yield
        except BaseException as exc:
            committed = False
            with contextlib.suppress(OSError):
                committed = commit.read_bytes() == data
            if committed:
                for path, blob in (after or {}).items():
                    self.write(path, blob)
            else:
                self.undo()
            if isinstance(exc, KeyboardInterrupt) and not isinstance(exc, Interrupted):
                raise Interrupted(done if committed else undone) from exc
            raise


def _read_key(path: Path, public: SSlibKey | None = None) -> CryptoSigner:
    try:
        private = load_pem_private_key(read_limited(path, KEY_MAX_BYTES), password=None)
        return CryptoSigner(private, public)
    except (ValueError, TypeError) as exc:  # FormatError is a ValueError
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
    """DIR and KEYDIR are folders (or absent), and KEYDIR is not DIR or inside it: whatever
    serves DIR would serve the keys."""
    for path, what in ((repo, "the repository"), (keydir, "--keys")):
        if os.path.lexists(path) and not path.is_dir():
            raise ShippingInputError(f"{what} {path}: not a folder")
    if keydir.resolve().is_relative_to(repo.resolve()):
        raise ShippingInputError(f"--keys {keydir} is inside the served folder {repo}")


@contextlib.contextmanager
def _locked(repo: Path) -> Iterator[None]:
    """Hold the repository's lock (waiting up to LOCK_WAIT_S for another writer's)."""
    with output_lock(_metadata_dir(repo), wait_s=LOCK_WAIT_S):
        yield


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


def _load(path: Path, role: type[Signed]) -> MetadataAny:
    """One role's metadata file, at most MAX_LENGTH bytes (what vehicles accept), of that
    role."""
    metadata: MetadataAny = Metadata.from_bytes(read_limited(path, MAX_LENGTH[role.type]))
    if not isinstance(metadata.signed, role):
        raise ValueError(f"{path.name} holds {metadata.signed.type} metadata, not {role.type}")
    return metadata


def _read_state(repo: Path) -> _State:
    """Follow timestamp -> snapshot -> targets, as a vehicle does (without the signature
    checks: this is the owner's own folder)."""
    meta = _metadata_dir(repo)
    try:
        # The newest N.root.json (what vehicles follow), not root.json: the copy for
        # provisioning, written after it
        found = (_ROOT_FILE.fullmatch(p.name) for p in meta.glob("*.root.json"))
        versions = [int(m[1]) for m in found if m]
        root = _load(meta / f"{max(versions, default=0)}.root.json", Root)
        timestamp = _load(meta / "timestamp.json", Timestamp)
        snapshot = _load(meta / f"{timestamp.signed.snapshot_meta.version}.snapshot.json", Snapshot)
        version = snapshot.signed.meta["targets.json"].version
        targets = _load(meta / f"{version}.targets.json", Targets)
    except (OSError, ValueError, KeyError, RecursionError, RepositoryError) as exc:
        raise ShippingInputError(f"{repo}: not a bundle repository ({exc})") from None
    return _State(root, targets, snapshot, timestamp)


def _settings(keydir: Path) -> dict[str, timedelta]:
    try:
        stored = load_json(read_limited(keydir / SETTINGS, KEY_MAX_BYTES), str(keydir / SETTINGS))
        periods = {role: timedelta(seconds=float(s)) for role, s in stored["expires"].items()}
        if set(periods) != set(ROLES) or not all(
            timedelta(0) < p <= MAX_PERIOD for p in periods.values()
        ):
            raise ValueError(f"expires is not a period per role, each up to {MAX_PERIOD.days} d")
        return periods
    except (
        OSError,
        ValueError,
        KeyError,
        TypeError,
        AttributeError,
        OverflowError,
    ) as exc:  # a FormatError from load_json is a ValueError
        raise ShippingInputError(f"{keydir}: not a repository key folder ({exc})") from None


def _bump(signed: Signed, period: timedelta) -> None:
    signed.version += 1
    signed.expires = _now() + period


def _commit(
    repo: Path,
    keydir: Path,
    state: _State,
    done: str,
    period: timedelta | None = None,
    files: Mapping[Path, bytes] | None = None,
) -> None:
    """Bump and re-sign targets, snapshot and timestamp, then write `files` (new targets) and
    the metadata, timestamp.json last (the commit point): a vehicle sees the new versions all
    at once or not at all, nothing is written when a signature cannot be made, and nothing
    stays when a write fails or is interrupted before timestamp.json. `done` is what an
    interrupt after it says."""
    periods = _settings(keydir)
    signers = {role: _signers(keydir, state.root.signed, role) for role in ROLES[1:]}
    meta = _metadata_dir(repo)
    unchanged = f"the repository is as it was (targets version {state.targets.signed.version})"
    targets, snapshot, timestamp = state.targets, state.snapshot, state.timestamp
    _bump(targets.signed, period or periods["targets"])
    _sign(targets, signers["targets"])
    snapshot.signed.meta["targets.json"] = MetaFile(version=targets.signed.version)
    _bump(snapshot.signed, period or periods["snapshot"])
    _sign(snapshot, signers["snapshot"])
    timestamp.signed.snapshot_meta = MetaFile(version=snapshot.signed.version)
    _bump(timestamp.signed, period or periods["timestamp"])
    _sign(timestamp, signers["timestamp"])
    final = timestamp.to_bytes()
    if len(targets.to_bytes()) > MAX_LENGTH["targets"]:
        raise ShippingInputError(
            f"{repo}: the targets metadata would exceed the {MAX_LENGTH['targets']} bytes "
            "vehicles accept"
        )
    writes = _Writes()
    with writes.until(meta / "timestamp.json", final, done, unchanged):
        for path, data in (files or {}).items():
            writes.write(path, data)
        writes.write(meta / f"{targets.signed.version}.targets.json", targets.to_bytes())
        writes.write(meta / f"{snapshot.signed.version}.snapshot.json", snapshot.to_bytes())
        writes.write(meta / "timestamp.json", final)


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
    (copied into KEYDIR), then new ed25519 keys. All or nothing: metadata/root.json, written
    last, is the commit point; a failure or an interrupt before it leaves no key, no
    metadata and no folder that init created."""
    repo, keydir = Path(repo), Path(keydir)
    thresholds, expires, keys = dict(thresholds or {}), dict(expires or {}), dict(keys or {})
    _check_dirs(repo, keydir)
    for name in (*thresholds, *expires, *keys):
        if name not in ROLES:
            raise ShippingInputError(f"unknown role {name!r} (roles: {', '.join(ROLES)})")
    if any(n < 1 for n in thresholds.values()):
        raise ShippingInputError("a threshold must be at least 1")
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
    settings = {"expires": {r: p.total_seconds() for r, p in periods.items()}}
    meta = _metadata_dir(repo)
    with _locked(repo):
        if (meta / "root.json").exists():
            raise ShippingInputError(f"{repo}: already a repository")
        if (keydir / SETTINGS).exists():
            raise ShippingInputError(f"{keydir}: already holds a repository's keys")
        writes = _Writes()
        final = root.to_bytes()
        done = f"{repo} was initialised (keys in {keydir})"
        with writes.until(
            meta / "root.json", final, done, "nothing was created: no key, no metadata"
        ):
            writes.folder(keydir, mode=0o700)
            for role, group in signers.items():
                for signer in group:
                    writes.key(keydir, role, signer)
            writes.write(
                keydir / SETTINGS, (json.dumps(settings, indent=1, sort_keys=True) + "\n").encode()
            )
            writes.folder(repo / "targets")
            writes.write(meta / "1.root.json", final)
            writes.write(meta / "1.targets.json", targets.to_bytes())
            writes.write(meta / "1.snapshot.json", snapshot.to_bytes())
            writes.write(meta / "timestamp.json", timestamp.to_bytes())
            writes.write(meta / "root.json", final)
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
    are published), then, holding the repository's lock, add it as the newest target of its
    vehicle class and re-sign targets, snapshot and timestamp (`expires`, when given, for all
    three)."""
    repo, keydir = Path(repo), Path(keydir)
    _check_dirs(repo, keydir)
    check_vehicle_class(vehicle_class)
    state = _read_state(repo)
    for role in ROLES[1:]:
        _signers(keydir, state.root.signed, role)
    data = read_limited(bundle_path, MAX_BUNDLE_BYTES)
    with tempfile.TemporaryDirectory() as scratch:
        copy = Path(scratch) / "bundle.zip"
        copy.write_bytes(data)
        try:
            bundle = Bundle.load(copy)
            bundle.verify()
        except BundleError as exc:  # named as the user named it, not as the private copy
            raise BundleError(str(exc).replace(str(copy), str(bundle_path))) from None
    target = f"{vehicle_class}/{bundle.bundle_id}.curves.zip"
    info = TargetFile.from_data(target, data, ["sha256"])
    served = (
        repo / "targets" / vehicle_class / f"{info.hashes['sha256']}.{bundle.bundle_id}.curves.zip"
    )
    with _locked(repo):
        state = _read_state(repo)  # as the lock holder before us left it
        sequence = state.targets.signed.version + 1
        custom = _custom(bundle, vehicle_class, sequence)
        info.unrecognized_fields["custom"] = custom
        state.targets.signed.targets[target] = info
        done = f"{target} was published (sequence {sequence})"
        _commit(repo, keydir, state, done, expires, {served: data})
    return Published(target, len(data), custom)


def resign(repo: str | Path, keydir: str | Path, expires: timedelta | None = None) -> int:
    """Re-sign targets, snapshot and timestamp with new versions and expiry dates (run before
    the timestamp expires, or vehicles refuse the repository as frozen); returns the new
    targets version."""
    repo, keydir = Path(repo), Path(keydir)
    _check_dirs(repo, keydir)
    with _locked(repo):
        state = _read_state(repo)
        done = f"re-signed as targets version {state.targets.signed.version + 1}"
        _commit(repo, keydir, state, done, expires)
    return state.targets.signed.version


def rotate_root(
    repo: str | Path,
    keydir: str | Path,
    threshold: int | None = None,
    expires: timedelta | None = None,
) -> int:
    """Replace the root keys: new ed25519 keys (threshold of them, default the old threshold)
    in a new root version signed by the old keys and the new ones, so a vehicle trusting
    the old root verifies the new one and follows it. Returns the new root version. The
    commit point is metadata/N.root.json (what vehicles look for); before it, a failure
    or an interrupt leaves no new key."""
    repo, keydir = Path(repo), Path(keydir)
    _check_dirs(repo, keydir)
    if threshold is not None and threshold < 1:
        raise ShippingInputError("a threshold must be at least 1")
    with _locked(repo):
        state = _read_state(repo)
        root = state.root
        old = _signers(keydir, root.signed, "root")
        count = root.signed.roles["root"].threshold if threshold is None else threshold
        new = [CryptoSigner.generate_ed25519() for _ in range(count)]
        for keyid in list(root.signed.roles["root"].keyids):
            root.signed.revoke_key(keyid, "root")
        for signer in new:
            root.signed.add_key(signer.public_key, "root")
        root.signed.roles["root"].threshold = count
        _bump(root.signed, expires or _settings(keydir)["root"])
        _sign(root, [*new, *old])
        meta, final, version = _metadata_dir(repo), root.to_bytes(), root.signed.version
        writes = _Writes()
        done = f"root version {version} was written"
        committed = meta / f"{version}.root.json"
        provision = {meta / "root.json": final}  # the copy vehicles are provisioned with
        undone = "the root is as it was (no new key kept)"
        with writes.until(committed, final, done, undone, after=provision):
            for signer in new:
                writes.key(keydir, "root", signer)
            writes.write(committed, final)
            writes.write(meta / "root.json", final)
    return version
