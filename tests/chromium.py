"""A page opened in headless Chromium through the DevTools protocol, for the report tests.

The protocol runs over `--remote-debugging-pipe` (NUL-separated JSON on file descriptors 3
and 4), so the standard library is enough: no WebSocket client. `open_page` loads a file and
returns what the tests assert on: console messages and exceptions, log entries, every
request the page made, each image's natural size, and optionally a screenshot.
"""

from __future__ import annotations

import base64
import fcntl
import json
import os
import select
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

CHROMIUM = shutil.which("chromium")
FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--remote-debugging-pipe",
)
HANG_S = 120.0
"""How long to wait for one answer before calling Chromium hung (not a speed claim)."""
IMAGES = (
    "JSON.stringify(Array.from(document.images).map(i => ({alt: i.alt, complete: i.complete, "
    "width: i.naturalWidth, height: i.naturalHeight})))"
)


@dataclass
class Page:
    """What loading one page produced."""

    console_errors: list[str]
    """console.error/assert calls, uncaught exceptions and error-level log entries."""
    requests: list[str]
    """The URL of every request the page made (the page itself first)."""
    images: list[dict[str, Any]]
    figures: int
    scripts: int
    dialogs: list[str]
    """Messages of alert/confirm/prompt dialogs the page opened."""
    screenshot: bytes | None


class _Pipe:
    """The browser end of the DevTools pipe: commands by id, events collected meanwhile."""

    def __init__(self, write_fd: int, read_fd: int) -> None:
        self.write_fd, self.read_fd = write_fd, read_fd
        self.buffer = b""
        self.events: list[dict[str, Any]] = []
        self.next_id = 0

    def _message(self) -> dict[str, Any]:
        while b"\0" not in self.buffer:
            ready, _, _ = select.select([self.read_fd], [], [], HANG_S)
            if not ready:
                raise TimeoutError(f"chromium sent nothing for {HANG_S:g} s")
            chunk = os.read(self.read_fd, 1 << 20)
            if not chunk:
                raise EOFError("chromium closed the DevTools pipe")
            self.buffer += chunk
        raw, self.buffer = self.buffer.split(b"\0", 1)
        message: dict[str, Any] = json.loads(raw)
        return message

    def call(self, method: str, session: str | None = None, **params: Any) -> dict[str, Any]:
        self.next_id += 1
        command: dict[str, Any] = {"id": self.next_id, "method": method, "params": params}
        if session is not None:
            command["sessionId"] = session
        os.write(self.write_fd, json.dumps(command).encode() + b"\0")
        while True:
            message = self._message()
            if message.get("id") == self.next_id:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                result: dict[str, Any] = message.get("result", {})
                return result
            self.events.append(message)

    def wait_for(self, method: str) -> None:
        if any(e.get("method") == method for e in self.events):
            return
        while True:
            message = self._message()
            self.events.append(message)
            if message.get("method") == method:
                return


def _errors(events: list[dict[str, Any]]) -> list[str]:
    found = []
    for event in events:
        method, params = event.get("method"), event.get("params", {})
        if method == "Runtime.consoleAPICalled" and params.get("type") in ("error", "assert"):
            found.append(
                " ".join(str(a.get("value", a.get("description"))) for a in params["args"])
            )
        elif method == "Runtime.exceptionThrown":
            found.append(str(params["exceptionDetails"].get("text")))
        elif method == "Log.entryAdded" and params["entry"].get("level") == "error":
            found.append(str(params["entry"].get("text")))
    return found


def open_page(path: Path, screenshot: bool = False) -> Page:
    """Load `path` in a fresh headless Chromium (its own profile folder) and report."""
    assert CHROMIUM is not None
    commands_r, commands_w = os.pipe()
    answers_r, answers_w = os.pipe()

    def descriptors() -> None:  # in the child: the pipe where Chromium expects it
        # Above 4 first: either end may be 3 or 4 already (and dup2 onto itself would keep
        # its close-on-exec flag).
        high = [fcntl.fcntl(fd, fcntl.F_DUPFD, 10) for fd in (commands_r, answers_w)]
        os.dup2(high[0], 3)
        os.dup2(high[1], 4)

    with tempfile.TemporaryDirectory(prefix="turbo-chromium-") as profile:
        process = subprocess.Popen(
            [CHROMIUM, *FLAGS, f"--user-data-dir={profile}", "about:blank"],
            preexec_fn=descriptors,
            close_fds=False,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        os.close(commands_r)
        os.close(answers_w)
        pipe = _Pipe(commands_w, answers_r)
        try:
            target = pipe.call("Target.createTarget", url="about:blank")["targetId"]
            session = pipe.call("Target.attachToTarget", targetId=target, flatten=True)["sessionId"]
            for domain in ("Runtime", "Log", "Page", "Network"):
                pipe.call(f"{domain}.enable", session)
            pipe.events.clear()  # about:blank's
            pipe.call("Page.navigate", session, url=path.resolve().as_uri())
            pipe.wait_for("Page.loadEventFired")
            images = json.loads(
                pipe.call("Runtime.evaluate", session, expression=IMAGES, returnByValue=True)[
                    "result"
                ]["value"]
            )
            figures, scripts = (
                pipe.call(
                    "Runtime.evaluate",
                    session,
                    expression=f"document.querySelectorAll('{tag}').length",
                    returnByValue=True,
                )["result"]["value"]
                for tag in ("figure", "script")
            )
            shot = None
            if screenshot:
                data = pipe.call("Page.captureScreenshot", session, captureBeyondViewport=True)
                shot = base64.b64decode(data["data"])
            requests = [
                e["params"]["request"]["url"]
                for e in pipe.events
                if e.get("method") == "Network.requestWillBeSent"
            ]
            dialogs = [
                str(e["params"].get("message"))
                for e in pipe.events
                if e.get("method") == "Page.javascriptDialogOpening"
            ]
            page = Page(
                _errors(pipe.events), requests, images, int(figures), int(scripts), dialogs, shot
            )
            pipe.call("Browser.close")
        finally:
            os.close(commands_w)
            os.close(answers_r)
            try:
                process.wait(timeout=HANG_S)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
    return page
