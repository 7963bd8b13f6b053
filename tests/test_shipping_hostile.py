"""`repo`, `publish`, `fetch` and `Bundle.load_installed` against a hostile user: malformed
and crafted inputs, paths that are the wrong kind of thing, Ctrl-C at every write. Each
case: the exit code, one line, and no file of the whole folder tree changed (repository,
keys and state folder included); the library reader raises one line and writes nothing."""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from hostile import assert_refused, digests, run_main
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from securesystemslib.signer import CryptoSigner
from shipping_sites import Site, bundles, installed_site, served, site, tree
from tuf.api.metadata import Metadata

import formats.atomic
from curves.bundle import Bundle
from curves.cli import main
from curves.errors import BundleError
from formats.cli import Terminated
from formats.errors import FormatError
from formats.state import (
    BUNDLE,
    BUNDLES,
    TARGET,
    TUF,
    read_fetch_record,
    read_install_record,
    signed_target,
)
from shipping import repository

pytestmark = pytest.mark.vehicle
__all__ = ["bundles", "installed_site", "served", "site"]  # fixtures
PROG = "turbo-curves"
DEEP = "[" * 100_000 + "]" * 100_000


def _refused(
    argv: list[str],
    folder: Path,
    needle: str,
    capsys: pytest.CaptureFixture[str],
    code: int = 2,
) -> None:
    before = digests(folder)
    got, err = run_main(main, argv, capsys)
    assert_refused(got, err, prog=PROG, needle=needle, folder=folder, before=before,
                   expected_code=code)  # fmt: skip


# --- repo init ----------------------------------------------------------------------------


def _init(tmp_path: Path, *extra: str) -> list[str]:
    return ["repo", "init", str(tmp_path / "repo"), "--keys", str(tmp_path / "keys"), *extra]


@pytest.mark.parametrize(
    ("extra", "make", "needle"),
    [
        ((), lambda t: (t / "repo").write_text("a file"), "the repository"),
        ((), lambda t: (t / "keys").write_text("a file"), "--keys"),
        (("--threshold", "snapshot=0"), None, "a threshold must be at least 1"),
        (("--threshold", "snapshot=-1"), None, "not a whole number"),
        (("--threshold", "snapshot=x"), None, "not a whole number"),
        (("--threshold", "bogus=1"), None, "is not ROLE=VALUE"),
        (("--expires", "timestamp=0d"), None, "is not a positive N"),
        (("--expires", "timestamp=1y"), None, "is not a positive N"),
        (("--expires", "timestamp=99999999999w"), None, "longer than a century"),
        (("--key", "targets=missing.pem"), None, "not an unencrypted PEM private key"),
        (("--key", "targets=."), None, "not an unencrypted PEM private key"),
        (
            ("--key", "targets=big.pem"),
            lambda t: (t / "big.pem").write_bytes(b"-" * 100_000),
            "100000 bytes, more than the 65536 allowed",
        ),
        (
            ("--key", "targets=k.pem", "--key", "snapshot=k.pem"),
            lambda t: (t / "k.pem").write_bytes(CryptoSigner.generate_ed25519().private_bytes),
            "one key is given for two roles",
        ),
    ],
)
def test_repo_init_refuses(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    extra: tuple[str, ...],
    make: Callable[[Path], object] | None,
    needle: str,
) -> None:
    monkeypatch.chdir(tmp_path)
    if make is not None:
        make(tmp_path)
    _refused(_init(tmp_path, *extra), tmp_path, needle, capsys)


def test_repo_init_refuses_an_existing_repository_and_keys(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(_init(tmp_path)) == 0
    _refused(_init(tmp_path), tmp_path, "already a repository", capsys)
    argv = ["repo", "init", str(tmp_path / "other"), "--keys", str(tmp_path / "keys")]
    _refused(argv, tmp_path, "already holds a repository's keys", capsys)


class _Stop(KeyboardInterrupt):
    """Ctrl-C at a chosen rename."""


def _interrupt_at(k: int) -> Callable[[Path, Path], None]:
    calls = []

    def hook(tmp: Path, target: Path) -> None:
        calls.append(target)
        if len(calls) == k:
            raise _Stop

    return hook


def _interrupted_at_each_write(
    argv: list[str],
    folder: Path,
    says: str,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    done: str | None = None,
) -> int:
    """Ctrl-C at each of the command's atomic writes in turn: exit 130, one line saying
    `says`, nothing changed; then the same command, uninterrupted, works (or, interrupted
    after its commit point, says `done`). Returns how many writes were interrupted."""
    k = 0
    while True:
        k += 1
        before = digests(folder)
        monkeypatch.setattr(formats.atomic, "BEFORE_RENAME", [_interrupt_at(k)])
        code, err = run_main(main, argv, capsys)
        monkeypatch.setattr(formats.atomic, "BEFORE_RENAME", [])
        if code == 0:
            return k - 1
        if done is not None and done in err:
            assert code == 130 and err.count("\n") == 1, err
            return k
        assert_refused(code, err, prog=PROG, needle=says, folder=folder, before=before,
                       expected_code=130)  # fmt: skip
        assert f"{PROG}: interrupted: " in err


def test_repo_init_interrupted_anywhere_leaves_nothing_and_then_works(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    writes = _interrupted_at_each_write(
        _init(tmp_path), tmp_path, "nothing was created: no key, no metadata", capsys, monkeypatch
    )
    assert writes == 6  # settings, 1.root, 1.targets, 1.snapshot, timestamp, root.json
    assert len(list((tmp_path / "keys").glob("*.pem"))) == 4


def test_a_failed_init_leaves_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A write that fails half-way (here the metadata folder's name is taken by a file)."""
    (tmp_path / "repo").mkdir()
    (tmp_path / "repo" / "targets").write_text("in the way")
    before = digests(tmp_path)
    code, err = run_main(main, _init(tmp_path), capsys)
    assert code == 2 and err.count("\n") == 1, err
    assert digests(tmp_path) == before and not (tmp_path / "keys").exists()
    (tmp_path / "repo" / "targets").unlink()
    assert main(_init(tmp_path)) == 0


# --- publish, resign, rotate-root ---------------------------------------------------------


def _publish(site: Site, bundle: Path | str, *extra: str) -> list[str]:
    return ["publish", str(bundle), "--repo", str(site.repo), "--keys", str(site.keys),
            "--vehicle-class", "car", *extra]  # fmt: skip


def _fifo(tmp_path: Path, bundle: Path) -> Path:
    """A named pipe: a reader that opened it as a file would wait for a writer forever."""
    os.mkfifo(tmp_path / "pipe.zip")
    return tmp_path / "pipe.zip"


def _not_a_zip(tmp_path: Path, bundle: Path) -> Path:
    (tmp_path / "x.zip").write_text("not a zip")
    return tmp_path / "x.zip"


def _bit_flip(tmp_path: Path, bundle: Path) -> Path:
    data = bytearray(bundle.read_bytes())
    data[len(data) // 2] ^= 0xFF
    (tmp_path / "flipped.zip").write_bytes(bytes(data))
    return tmp_path / "flipped.zip"


@pytest.mark.parametrize(
    ("bundle", "extra", "needle"),
    [
        (lambda t, b: t / "missing.zip", (), "missing.zip: missing"),
        (lambda t, b: t, (), "not a regular file"),
        (_fifo, (), "not a regular file"),
        (_not_a_zip, (), "x.zip"),
        (_bit_flip, (), "flipped.zip"),
        (lambda t, b: b, ("--vehicle-class", "../x"), "vehicle class '../x'"),
        (lambda t, b: b, ("--vehicle-class", "x" * 65), "is not 1-64 letters"),
        (lambda t, b: b, ("--expires", "0d"), "is not a positive N"),
    ],
    ids=[
        "missing",
        "a folder",
        "a FIFO",
        "not a zip",
        "bit flip",
        "class ..",
        "class long",
        "expires",
    ],
)
def test_publish_refuses_bad_input(
    installed_site: Site,
    bundles: list[Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    bundle: Callable[[Path, Path], Path],
    extra: tuple[str, ...],
    needle: str,
) -> None:
    path = bundle(tmp_path, bundles[1])
    _refused(_publish(installed_site, path, *extra), tmp_path, needle, capsys)


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        (lambda s: (s.repo / "metadata" / "timestamp.json").write_text("{"), "not a bundle repo"),
        (lambda s: (s.repo / "metadata" / "timestamp.json").write_text(DEEP), "not a bundle repo"),
        (
            lambda s: shutil.copy(
                s.repo / "metadata" / "root.json", s.repo / "metadata" / "timestamp.json"
            ),
            "holds root metadata, not timestamp",
        ),
        (
            lambda s: (s.repo / "metadata" / "timestamp.json").write_bytes(b" " * 20_000),
            "more than the 16384 allowed",
        ),
        (lambda s: shutil.rmtree(s.repo / "metadata"), "not a bundle repository"),
        (lambda s: [k.unlink() for k in s.keys.glob("targets.*.pem")], "0 of the targets role's"),
        (
            lambda s: [k.write_text("garbage") for k in s.keys.glob("snapshot.*.pem")],
            "not an unencrypted PEM private key",
        ),
        (lambda s: (s.keys / "repository.json").write_text(DEEP), "not a repository key folder"),
        (
            lambda s: (s.keys / "repository.json").write_text('{"expires": {"root": "inf"}}'),
            "not a repository key folder",
        ),
    ],
    ids=[
        "ts not JSON",
        "ts deep",
        "ts is a root",
        "ts huge",
        "no metadata",
        "no targets key",
        "bad snapshot key",
        "settings deep",
        "settings inf",
    ],
)
def test_repository_commands_refuse_a_damaged_repository_or_key_folder(
    installed_site: Site,
    bundles: list[Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    change: Callable[[Site], object],
    needle: str,
) -> None:
    change(installed_site)
    site = installed_site
    for argv in (
        _publish(site, bundles[1]),
        ["repo", "resign", str(site.repo), "--keys", str(site.keys)],
    ):
        _refused(argv, tmp_path, needle, capsys)


def test_rotate_root_refuses_a_threshold_below_one(
    installed_site: Site, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["repo", "rotate-root", str(installed_site.repo), "--keys", str(installed_site.keys)]
    _refused([*argv, "--threshold", "0"], tmp_path, "a threshold must be at least 1", capsys)
    _refused([*argv, "--threshold", "two"], tmp_path, "not a whole number", capsys)
    with pytest.raises(repository.ShippingInputError, match="at least 1"):
        repository.rotate_root(installed_site.repo, installed_site.keys, threshold=0)


@pytest.mark.parametrize("command", ["publish", "resign", "rotate-root"])
def test_repository_commands_interrupted_anywhere_leave_the_repository_as_it_was(
    installed_site: Site,
    bundles: list[Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    command: str,
) -> None:
    site = installed_site
    repo = [str(site.repo), "--keys", str(site.keys)]
    argv, says = {
        "publish": (_publish(site, bundles[1]), "the repository is as it was (targets version 2)"),
        "resign": (["repo", "resign", *repo], "the repository is as it was (targets version 2)"),
        "rotate-root": (["repo", "rotate-root", *repo], "the root is as it was (no new key kept)"),
    }[command]
    done = "root version 2 was written" if command == "rotate-root" else None
    writes = _interrupted_at_each_write(argv, tmp_path, says, capsys, monkeypatch, done)
    # publish: the bundle, targets, snapshot, timestamp; rotate-root: 2.root.json, then (its
    # commit made) root.json, finished although interrupted
    assert writes == {"publish": 4, "resign": 3, "rotate-root": 2}[command]
    meta = site.repo / "metadata"
    assert (meta / "root.json").read_bytes() == max(meta.glob("[0-9].root.json")).read_bytes()
    assert len(list(site.keys.glob("root.*.pem"))) == (2 if command == "rotate-root" else 1)
    assert site.fetch().status == ("installed" if command == "publish" else "current")


def test_an_interrupt_after_the_commit_says_it_was_published(
    installed_site: Site,
    bundles: list[Path],
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Ctrl-C after timestamp.json was renamed into place (while stale temporaries are
    cleared): the publish happened, and the message says so."""
    real = formats.atomic.remove_stale_temporaries

    def late(target: Any, names: Any = None) -> Any:
        if Path(target).name == "timestamp.json":
            raise KeyboardInterrupt
        return real(target, names)

    monkeypatch.setattr(formats.atomic, "remove_stale_temporaries", late)
    code, err = run_main(main, _publish(installed_site, bundles[1]), capsys)
    assert code == 130 and "was published (sequence 3)" in err, err
    monkeypatch.undo()
    assert installed_site.fetch().status == "installed"


# --- fetch --------------------------------------------------------------------------------


def _fetch(site: Site, *, root: Path | None = None, **overrides: str) -> list[str]:
    options = {"--repo": site.url, "--root": str(root or site.root), "--state": str(site.state),
               "--vehicle-class": "car", **overrides}  # fmt: skip
    return ["fetch", *(item for pair in options.items() for item in pair)]


def _root_signed_by_a_stranger(site: Site, path: Path) -> None:
    metadata: Metadata[Any] = Metadata.from_file(str(site.root))
    metadata.signatures.clear()
    metadata.sign(CryptoSigner.generate_ed25519())
    path.write_bytes(metadata.to_bytes())


@pytest.mark.parametrize(
    ("root", "overrides", "needle"),
    [
        (None, {"--repo": "ftp://x"}, "is not an http(s) URL"),
        (None, {"--repo": "bundles.example"}, "is not an http(s) URL"),
        (None, {"--repo": "http://"}, "is not an http(s) URL with a host"),
        (None, {"--repo": "http://127.0.0.1:99999"}, "Port out of range"),
        (None, {"--vehicle-class": "../up"}, "vehicle class '../up'"),
        (None, {"--timeout": "0"}, "--timeout '0'"),
        (lambda s, p: None, {}, "not a trusted TUF root"),  # missing
        (lambda s, p: p.write_text("{"), {}, "not a trusted TUF root"),
        (lambda s, p: p.write_text(DEEP), {}, "not a trusted TUF root"),
        (lambda s, p: p.write_bytes(b" " * 600_000), {}, "more than the 512000 allowed"),
        (lambda s, p: os.mkfifo(p), {}, "not a regular file"),
        (
            lambda s, p: shutil.copy(s.repo / "metadata" / "timestamp.json", p),
            {},
            "not a trusted TUF root",
        ),
        (_root_signed_by_a_stranger, {}, "not a trusted TUF root"),
        (None, {"--state": "STATE_FILE"}, "not a folder"),
    ],
    ids=[
        "ftp",
        "no scheme",
        "no host",
        "bad port",
        "class",
        "timeout",
        "root missing",
        "root not JSON",
        "root deep",
        "root huge",
        "root a FIFO",
        "root is a timestamp",
        "root unsigned",
        "state a file",
    ],
)
def test_fetch_refuses_bad_input(
    installed_site: Site,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    root: Callable[[Site, Path], object] | None,
    overrides: dict[str, str],
    needle: str,
) -> None:
    bad_root = None
    if root is not None:
        bad_root = tmp_path / "bad-root.json"
        root(installed_site, bad_root)
    if overrides.get("--state") == "STATE_FILE":
        (tmp_path / "state-file").write_text("mine")
        overrides = {"--state": str(tmp_path / "state-file")}
    _refused(_fetch(installed_site, root=bad_root, **overrides), tmp_path, needle, capsys)


def test_a_refused_fetch_is_one_line_and_changes_nothing(
    installed_site: Site, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = _fetch(installed_site, **{"--vehicle-class": "bus"})
    _refused(argv, tmp_path, "no bundle for vehicle class bus", capsys, code=1)


@pytest.mark.parametrize(("signal", "exit_code"), [(KeyboardInterrupt, 130), (Terminated, 143)])
def test_fetch_interrupted_says_what_stays_in_use(
    installed_site: Site,
    bundles: list[Path],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
    signal: type[KeyboardInterrupt],
    exit_code: int,
) -> None:
    """Ctrl-C exits 130, SIGTERM (raised as formats.cli.Terminated) 143, one line each."""
    installed_site.publish(bundles[1])
    before = tree(installed_site.state / BUNDLES)
    monkeypatch.setattr(Bundle, "verify", lambda self: (_ for _ in ()).throw(signal))
    code, err = run_main(main, _fetch(installed_site), capsys)
    assert code == exit_code and err.count("\n") == 1, err
    assert f"installed bundle {installed_site.installed_id()[:16]} (current) stays in use" in err
    assert tree(installed_site.state / BUNDLES) == before
    assert not (installed_site.state / "downloads").exists()


# --- Bundle.load_installed ----------------------------------------------------------------


def _relink(target: str) -> Callable[[Path], None]:
    def change(state: Path) -> None:
        (state / "current").unlink()
        (state / "current").symlink_to(target)

    return change


def _replace_current(make: Callable[[Path], None]) -> Callable[[Path], None]:
    def change(state: Path) -> None:
        (state / "current").unlink()
        make(state / "current")

    return change


def _in_current(name: str, write: Callable[[Path], object]) -> Callable[[Path], None]:
    def change(state: Path) -> None:
        path = state / "current" / name
        path.unlink()
        write(path)

    return change


def _bundle_via_a_link(state: Path) -> None:
    """The signed file, byte for byte, but reached through a link out of the state folder."""
    path = state / "current" / BUNDLE
    copy = state.parent / "outside-copy.zip"
    shutil.move(path, copy)
    path.symlink_to(copy)


STATE_ATTACKS: dict[str, tuple[Callable[[Path], None], str]] = {
    "absolute link": (_relink("/etc"), "points outside the state folder"),
    "link via ..": (_relink("bundles/../../x"), "points outside the state folder"),
    "link to itself": (_relink("current"), "points outside the state folder"),
    "link to a non-ID": (_relink("bundles/mine"), "points outside the state folder"),
    "current a file": (_replace_current(lambda p: p.write_text("x")), "not a link fetch made"),
    "current a folder": (_replace_current(lambda p: p.mkdir()), "not a link fetch made"),
    "record huge": (
        _in_current(TARGET, lambda p: p.write_bytes(b" " * 2_000_000)),
        "more than the 1048576 allowed",
    ),
    "record deep": (_in_current(TARGET, lambda p: p.write_text(DEEP)), "nested deeper than 64"),
    "record a list": (_in_current(TARGET, lambda p: p.write_text("[]")), "not an object"),
    "record a FIFO": (_in_current(TARGET, lambda p: os.mkfifo(p)), "not a regular file"),
    "record types": (
        _in_current(TARGET, lambda p: p.write_text('{"target": 1, "custom": {}}')),
        "not an install record",
    ),
    "bundle via a link": (_bundle_via_a_link, "not a regular file"),
    "bundle a folder": (_in_current(BUNDLE, lambda p: p.mkdir()), "not a regular file"),
}


@pytest.mark.parametrize("attack", STATE_ATTACKS, ids=list(STATE_ATTACKS))
def test_load_installed_refuses_a_crafted_state_folder(
    installed_site: Site, bundles: list[Path], attack: str
) -> None:
    state = installed_site.state
    change, needle = STATE_ATTACKS[attack]
    change(state)
    before = digests(state.parent)
    with pytest.raises(BundleError) as raised:  # no previous: nothing to fall back to
        Bundle.load_installed(state)
    message = str(raised.value)
    assert needle in message and "\n" not in message, message
    assert digests(state.parent) == before


@pytest.mark.parametrize(
    ("write", "needle"),
    [
        ("{", "not JSON"),
        (DEEP, "nested deeper than 64"),
        ('{"signed": {"targets": []}}', "does not list target"),
        ('{"signed": {"targets": {"T": {"length": true, "hashes": {}}}}}', "does not list"),
        (" " * 5_000_001, "more than the 5000000 allowed"),
    ],
)
def test_load_installed_refuses_crafted_targets_metadata(
    installed_site: Site, write: str, needle: str
) -> None:
    (installed_site.state / TUF / "targets.json").write_text(write)
    with pytest.raises(BundleError, match=needle):
        Bundle.load_installed(installed_site.state)


# --- the state folder's readers, fuzzed ----------------------------------------------------

JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4)
    ),
    max_leaves=20,
)
RECORDISH = st.fixed_dictionaries(
    {},
    optional={
        "target": JSON,
        "length": JSON,
        "hashes": st.one_of(JSON, st.fixed_dictionaries({"sha256": JSON})),
        "custom": st.one_of(
            JSON,
            st.fixed_dictionaries(
                {"bundle_id": st.sampled_from(["0" * 64, "x"]), "sequence": JSON}
            ),
        ),
        "kind": st.sampled_from(["turbo-vehicle-state", "x"]),
        "written": st.one_of(JSON, st.lists(st.text(max_size=12), max_size=4)),
    },
)


@settings(
    max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(data=st.one_of(st.binary(max_size=200), RECORDISH.map(lambda r: json.dumps(r).encode())))
def test_state_readers_take_any_bytes(tmp_path: Path, data: bytes) -> None:
    """A record reader returns a record or raises FormatError: never anything else."""
    (tmp_path / TARGET).write_bytes(data)
    (tmp_path / "turbo-state.json").write_bytes(data)
    (tmp_path / TUF).mkdir(exist_ok=True)
    (tmp_path / TUF / "targets.json").write_bytes(data)
    for read in (
        lambda: read_install_record(tmp_path),
        lambda: read_fetch_record(tmp_path),
        lambda: signed_target(tmp_path, "T"),
    ):
        try:
            read()
        except FormatError as exc:
            assert "\n" not in str(exc)
