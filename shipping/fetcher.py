"""The vehicle's HTTP fetcher for tuf.ngclient: every request ends by the fetch's deadline.

ngclient's own fetcher (urllib3) times out only between received bytes, so a server that
drips a file one byte every 20 s, or holds the headers back, keeps a fetch alive for hours.
This one (ngclient's FetcherInterface over http.client) gives each wait for data at most
REQUEST_TIMEOUT_S, and the whole fetch one deadline: a watchdog shuts the socket when the
deadline passes, whatever the request is waiting for. Its errors name the file (relative to
the repository URL) and say what happened: too slow, connection refused, an HTTP status.
It follows no redirects and uses no proxy (docs/shipping.md).
"""

from __future__ import annotations

import contextlib
import http.client
import socket
import threading
import time
from collections.abc import Iterator
from urllib.parse import urlsplit

from tuf.api import exceptions
from tuf.ngclient.fetcher import FetcherInterface

from formats.header import toolkit_version

REQUEST_TIMEOUT_S = 30.0
"""The longest a request waits for the connection or for more data (ngclient's default)."""
CHUNK = 1 << 16


def _shut(sock: socket.socket, expired: threading.Event) -> None:
    """The watchdog: mark the request late and unblock whatever waits on its socket (the
    plain socket's shutdown, also under TLS: the reader then sees the connection end)."""
    expired.set()
    with contextlib.suppress(OSError):  # already closed
        socket.socket.shutdown(sock, socket.SHUT_RDWR)


class DeadlineFetcher(FetcherInterface):
    """ngclient's fetcher with one overall deadline (time.monotonic() seconds) for all the
    requests of a fetch, `timeout_s` long, and a per-request wait of at most
    `request_timeout_s`."""

    def __init__(
        self,
        base_url: str,
        deadline: float,
        timeout_s: float,
        request_timeout_s: float = REQUEST_TIMEOUT_S,
    ) -> None:
        self.base = base_url.rstrip("/") + "/"
        self.deadline, self.timeout_s, self.request_timeout_s = (
            deadline,
            timeout_s,
            request_timeout_s,
        )
        self.user_agent = f"turbo-toolkit/{toolkit_version()}"

    def _left(self) -> float:
        return self.deadline - time.monotonic()

    def _name(self, url: str) -> str:
        return url.removeprefix(self.base)

    def _late(self, url: str, received: int | None = None) -> exceptions.SlowRetrievalError:
        got = "" if received is None else f" ({received} bytes received)"
        return exceptions.SlowRetrievalError(
            f"{self._name(url)} was too slow: not received within the fetch's deadline of "
            f"{self.timeout_s:g} s (--timeout){got}"
        )

    def _error(self, url: str, exc: BaseException, expired: threading.Event) -> Exception:
        """The DownloadError (ngclient's kind) that says what went wrong with a request."""
        name = self._name(url)
        if expired.is_set() or self._left() <= 0:
            return self._late(url)
        if isinstance(exc, TimeoutError):  # socket.timeout: nothing for request_timeout_s
            return exceptions.SlowRetrievalError(
                f"{name} was too slow: no data for {self.request_timeout_s:g} s"
            )
        if isinstance(exc, ConnectionRefusedError):
            parts = urlsplit(url)
            return exceptions.DownloadError(
                f"{name}: connection refused by {parts.hostname}:{parts.port or '(default)'}"
            )
        if isinstance(exc, OSError):
            return exceptions.DownloadError(f"{name}: {exc.strerror or exc}")
        return exceptions.DownloadError(f"{name}: {type(exc).__name__} {exc}".rstrip())

    def _fetch(self, url: str) -> Iterator[bytes]:
        """Connect and read the status and headers now (their errors are ngclient's download
        errors), and return the body's chunks."""
        parts = urlsplit(url)
        expired = threading.Event()
        left = self._left()
        if left <= 0:
            raise self._late(url)
        kind = (
            http.client.HTTPSConnection if parts.scheme == "https" else http.client.HTTPConnection
        )
        conn = kind(parts.hostname or "", parts.port, timeout=min(self.request_timeout_s, left))
        watchdog: threading.Timer | None = None
        try:
            conn.connect()
            sock = conn.sock
            assert sock is not None
            watchdog = threading.Timer(self._left(), _shut, (sock, expired))
            watchdog.daemon = True
            watchdog.start()
            path = parts.path + (f"?{parts.query}" if parts.query else "")
            conn.request("GET", path or "/", headers={"User-Agent": self.user_agent})
            response = conn.getresponse()
        except (OSError, http.client.HTTPException) as exc:
            if watchdog is not None:
                watchdog.cancel()
            conn.close()
            raise self._error(url, exc, expired) from exc
        except BaseException:
            if watchdog is not None:
                watchdog.cancel()
            conn.close()
            raise
        if response.status != 200:
            watchdog.cancel()
            conn.close()
            raise exceptions.DownloadHTTPError(
                f"{self._name(url)}: HTTP {response.status} {response.reason}".rstrip(),
                response.status,
            )
        return self._chunks(url, conn, sock, response, watchdog, expired)

    def _chunks(
        self,
        url: str,
        conn: http.client.HTTPConnection,
        sock: socket.socket,
        response: http.client.HTTPResponse,
        watchdog: threading.Timer,
        expired: threading.Event,
    ) -> Iterator[bytes]:
        received = 0
        try:
            while True:
                left = self._left()
                if left <= 0 or expired.is_set():
                    raise self._late(url, received)
                sock.settimeout(min(self.request_timeout_s, left))
                try:
                    chunk = response.read1(CHUNK)
                except (OSError, http.client.HTTPException) as exc:
                    raise self._error(url, exc, expired) from exc
                if not chunk:
                    break
                received += len(chunk)
                yield chunk
            if expired.is_set():  # the watchdog ended the body: it is not whole
                raise self._late(url, received)
            if response.length:  # the server closed before the length it announced
                raise exceptions.DownloadError(
                    f"{self._name(url)}: the connection closed after {received} bytes, "
                    f"{response.length} short"
                )
        finally:
            watchdog.cancel()
            response.close()
            conn.close()
