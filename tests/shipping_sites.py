"""What the shipping tests share: small bundles, a repository served over HTTP on 127.0.0.1
(an ordinary one, and ones that drip, stall or refuse), and one vehicle's state folder."""

from __future__ import annotations

import contextlib
import functools
import os
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import pyarrow as pa
import pytest
from helpers import ReferenceTables

from curves.build import write_bundle
from curves.bundle import Bundle
from curves.compile import Settings, compile_rows, rtt_grid
from formats.bundle import bundle_id, read_archive, write_archive
from formats.digest import file_sha256
from shipping import repository, vehicle
from shipping.vehicle import fetch, installed

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bundles(
    reference_tables: ReferenceTables, tmp_path_factory: pytest.TempPathFactory
) -> list[Path]:
    """Three small, different bundles (five cameras; three RTT grids)."""
    rows, accuracies = reference_tables
    folder = tmp_path_factory.mktemp("bundles")
    paths = []
    for i, step in enumerate((20, 25, 50)):
        path = folder / f"b{i}.curves.zip"
        settings = Settings(rtt_ms=rtt_grid(0, 100, step))
        write_bundle(path, compile_rows(rows[:12], accuracies, settings), [])
        paths.append(path)
    return paths


def with_steps(src: Path, dst: Path, edit: Callable[[pa.Table], pa.Table]) -> Path:
    """A copy of bundle `src` whose steps table `edit` changed, written with digests that match
    (formats.bundle.write_archive): it loads, as a bundle anyone could build would."""
    archive = read_archive(src)
    tables = {**archive.tables, "steps.parquet": edit(archive.tables["steps.parquet"])}
    generated = {"schema_version", "kind", "created", "toolkit", "machine", "format", "members"}
    fields = {k: v for k, v in archive.manifest.items() if k not in {*generated, "units"}}
    write_archive(dst, tables, fields)
    return dst


class _Quiet(SimpleHTTPRequestHandler):
    def log_message(self, format: str, *args: Any) -> None:
        pass


@dataclass(frozen=True)
class Site:
    """A repository, its keys, the URL it is served at, and one vehicle's state folder."""

    repo: Path
    keys: Path
    url: str
    root: Path
    state: Path

    def publish(self, bundle: Path, vehicle_class: str = "car") -> repository.Published:
        return repository.publish(bundle, self.repo, self.keys, vehicle_class)

    def fetch(self, vehicle_class: str = "car", **kwargs: Any) -> vehicle.Fetched:
        return fetch(self.url, self.root, self.state, vehicle_class, **kwargs)

    def metadata(self, name: str) -> Path:
        return self.repo / "metadata" / name

    def newest(self, role: str) -> Path:
        """The newest versioned metadata file of `role` (N.targets.json, N.snapshot.json)."""
        files = self.repo.glob(f"metadata/*.{role}.json")
        return max(files, key=lambda p: int(p.name.split(".")[0]))

    def served(self, bundle: Path, vehicle_class: str = "car") -> Path:
        """The file the repository serves for a published bundle."""
        return next(self.repo.glob(f"targets/{vehicle_class}/*.{bundle_id(bundle)}.curves.zip"))

    def installed_id(self, link: str = "current") -> str:
        record = installed(self.state, link)
        assert record is not None, f"{link} is not a checked install"
        return record.bundle_id


@contextlib.contextmanager
def serve(folder: Path, handler: type[SimpleHTTPRequestHandler] = _Quiet) -> Iterator[str]:
    """The folder over HTTP on 127.0.0.1 at an ephemeral port, closed afterwards."""
    server = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(handler, directory=folder))
    thread = threading.Thread(target=server.serve_forever, args=(0.05,), daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()
        thread.join()


def make_site(tmp_path: Path, url: str, **init: Any) -> Site:
    root = repository.init(tmp_path / "repo", tmp_path / "keys", **init)
    provisioned = tmp_path / "provisioned-root.json"
    provisioned.write_bytes(root.read_bytes())
    return Site(tmp_path / "repo", tmp_path / "keys", url, provisioned, tmp_path / "vehicle")


@pytest.fixture
def served(tmp_path: Path) -> Iterator[str]:
    (tmp_path / "repo").mkdir()
    with serve(tmp_path / "repo") as url:
        yield url


@pytest.fixture
def site(tmp_path: Path, served: str) -> Site:
    return make_site(tmp_path, served)


@pytest.fixture
def installed_site(site: Site, bundles: list[Path]) -> Site:
    """A vehicle that has installed bundles[0]; bundles[1] is published next by the test."""
    site.publish(bundles[0])
    assert site.fetch().status == "installed"
    return site


def tree(folder: Path) -> dict[str, str]:
    """Every path under `folder` (and whether it is a folder, a link and where it points, or
    a file and its SHA-256): what a command must leave as it was."""
    found = {}
    for path in sorted(folder.rglob("*")):
        rel = str(path.relative_to(folder))
        if path.is_symlink():
            found[rel] = "-> " + os.readlink(path)
        elif path.is_dir():
            found[rel] = "folder"
        else:
            found[rel] = file_sha256(path)
    return found


def assert_in_use(site: Site, bundle: Path) -> None:
    """`bundle` is the install `current` names, and what Bundle.load_installed returns, with
    nothing to note."""
    assert site.installed_id() == bundle_id(bundle)
    loaded = Bundle.load_installed(site.state)
    assert loaded.bundle_id == bundle_id(bundle)
    assert loaded.install_note is None, loaded.install_note


# --- servers that misbehave ---------------------------------------------------------------


class Misbehaving(_Quiet):
    """Serves the folder, except the file named `slow`, which it answers as `how` says:
    "drip" (headers, then one byte every `every` s), "stall" (headers, then nothing) or
    "headers" (the status line, then the headers one byte every `every` s). It stops when
    `stop` is set, so the server's shutdown ends it."""

    slow = ""
    how = "drip"
    every = 0.05
    stop = threading.Event()

    def do_GET(self) -> None:
        if not self.path.endswith(self.slow):
            super().do_GET()
            return
        with contextlib.suppress(OSError):
            data = Path(self.translate_path(self.path)).read_bytes()
            if self.how == "headers":
                self.wfile.write(b"HTTP/1.0 200 OK\r\n")
                self._drip(f"Content-Length: {len(data)}\r\n\r\n".encode() + data)
                return
            self.send_response(200)
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.flush()
            if self.how == "stall":
                self.stop.wait()
            else:
                self._drip(data)

    def _drip(self, data: bytes) -> None:
        for i in range(len(data)):
            if self.stop.wait(self.every):
                return
            self.wfile.write(data[i : i + 1])
            self.wfile.flush()


@contextlib.contextmanager
def misbehaving(folder: Path, slow: str, how: str) -> Iterator[str]:
    """`serve(folder)` with `slow` answered as `how` (Misbehaving)."""
    handler = type("Handler", (Misbehaving,), {"slow": slow, "how": how, "stop": threading.Event()})
    with serve(folder, handler) as url:
        try:
            yield url
        finally:
            handler.stop.set()


def refused_url() -> str:
    """A URL on 127.0.0.1 where nothing listens (a port just bound and released)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    return f"http://127.0.0.1:{port}"


def wait_until(condition: Callable[[], bool], what: str) -> None:
    """Poll `condition` until it holds (a background thread reaching a point); the test fails
    with `what` if it never does within a minute (a bound for a hung test, not a timing
    assertion)."""
    for _ in range(1200):
        if condition():
            return
        time.sleep(0.05)
    raise AssertionError(f"never happened: {what}")
