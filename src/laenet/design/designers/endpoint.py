"""The HTTP exchange with an OpenAI-compatible endpoint, bounded in bytes and time
(docs/trust-boundary.md#trust-boundary).

:class:`Endpoint` sends one JSON request (``POST``, or ``GET`` without a body) over a fresh connection (the
standard library's :mod:`http.client`: TCP, TLS with the system's certificates, an ``https_proxy`` /
``http_proxy`` of the environment, or a Unix socket) and reads the reply under three rules that no answer
can bend:

* **one deadline per request**: connecting, sending, the status line and every byte of the body, or of a
  stream of server-sent events, share one time limit; a watchdog shuts the socket down when it passes, so a
  body dripped one byte at a time ends at the deadline, not at a per-read timeout;
* **a size cap while reading**: a body (or a stream) beyond ``max_bytes`` is given up on at the first byte
  too many (a ``Content-Length`` beyond it, at once), before anything is parsed, journaled or cached;
* **no redirects**: a 3xx answer is an error that names where it pointed, the same host included (the
  request, with its prompt and key, goes only to the URL given).

Bodies are parsed as strict JSON (:func:`~laenet.design.sandbox.untrusted.strict_json`: UTF-8, no
``NaN``/``Infinity``, no number beyond a float, bounded nesting).  The typed models of a chat completion
are :mod:`laenet.design.designers.chat_reply`.
"""

from __future__ import annotations

import http.client
import json
import socket
import ssl
import threading
import time
import urllib.parse
import urllib.request
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from laenet.design.sandbox.untrusted import plain_text, strict_json

READ_CHUNK = 65536
MAX_ERROR_BYTES = 65536  # of an HTTP error's body, read for its message
MAX_EVENT_BYTES = 1 << 20  # one server-sent event
USER_AGENT = "laenet"


class EndpointFailure(Exception):
    """Why an exchange failed, in words that name no endpoint (the caller adds it); ``retry`` where asking
    again may help (a connection refused or reset: not a timeout, a size or a form)."""

    def __init__(self, message: str, retry: bool = False) -> None:
        super().__init__(message)
        self.retry = retry


class EndpointTimeout(EndpointFailure):
    """The request's deadline passed (the connection is closed)."""


class EndpointStatus(EndpointFailure):
    """The endpoint answered an HTTP status other than 200: ``status`` and its message (plain text)."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message, retry=status == 429 or status >= 500)
        self.status = status


@dataclass(frozen=True)
class Reply:
    """A 200 answer: its body, at most the request's ``max_bytes``."""

    body: bytes
    content_type: str


class _Watchdog:
    """Shuts a connection's socket down when the deadline passes, from a thread of its own: a read blocked on
    it returns at once, however the server paces its bytes."""

    def __init__(self, connection: http.client.HTTPConnection, deadline: float) -> None:
        self.fired = False
        self._connection = connection
        self._lock = threading.Lock()
        self._timer = threading.Timer(max(0.0, deadline - time.monotonic()), self._fire)
        self._timer.daemon = True
        self._timer.start()

    def _fire(self) -> None:
        with self._lock:
            self.fired = True
            sock = self._connection.sock
            if sock is not None:
                try:
                    sock.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def cancel(self) -> None:
        self._timer.cancel()


class _UnixConnection(http.client.HTTPConnection):
    """HTTP over a Unix socket at ``path`` (the ``Host`` header still names the URL's host)."""

    def __init__(self, path: Path, host: str, timeout: float) -> None:
        super().__init__(host, timeout=timeout)
        self.unix_path = str(path)

    def connect(self) -> None:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.settimeout(self.timeout)
        try:
            sock.connect(self.unix_path)
        except OSError:
            sock.close()
            raise
        self.sock = sock


class Endpoint:
    """Requests to ``base_url`` (``http`` or ``https``; over the Unix socket ``unix_socket`` where given)."""

    def __init__(self, base_url: str, unix_socket: Path | None = None) -> None:
        parts = urllib.parse.urlsplit(base_url)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            raise ValueError(f"not an http(s) URL: {base_url!r}")
        self.base_url = base_url.rstrip("/")
        self.scheme = parts.scheme
        self.host = parts.hostname
        self.port = parts.port or (443 if parts.scheme == "https" else 80)
        self.path = parts.path.rstrip("/")
        self.unix_socket = unix_socket
        self._ssl: ssl.SSLContext | None = ssl.create_default_context() if parts.scheme == "https" else None

    def url(self, path: str) -> str:
        return f"{self.base_url}{path}"

    def _connection(self, timeout: float) -> tuple[http.client.HTTPConnection, str]:
        """A connection and the request target (a path, or the absolute URL for a plain-HTTP proxy)."""
        netloc = self.host if self.port in (80, 443) else f"{self.host}:{self.port}"
        if self.unix_socket is not None:
            return _UnixConnection(self.unix_socket, netloc, timeout), ""
        proxy = None if urllib.request.proxy_bypass(self.host) else urllib.request.getproxies().get(self.scheme)
        if proxy:
            via = urllib.parse.urlsplit(proxy if "://" in proxy else f"http://{proxy}")
            proxy_host, proxy_port = via.hostname or "", via.port or 80
            if self.scheme == "https":
                connection: http.client.HTTPConnection = http.client.HTTPSConnection(
                    proxy_host, proxy_port, timeout=timeout, context=self._ssl
                )
                connection.set_tunnel(self.host, self.port)
                return connection, ""
            return http.client.HTTPConnection(proxy_host, proxy_port, timeout=timeout), f"http://{netloc}"
        if self.scheme == "https":
            return http.client.HTTPSConnection(self.host, self.port, timeout=timeout, context=self._ssl), ""
        return http.client.HTTPConnection(self.host, self.port, timeout=timeout), ""

    @contextmanager
    def exchange(
        self,
        path: str,
        body: Mapping[str, Any] | None,
        headers: Mapping[str, str],
        timeout_s: float,
        max_bytes: int,
    ) -> Iterator[_Response]:
        """Send the request (``POST`` with the JSON ``body``, ``GET`` without) and yield its 200 answer for
        reading within ``timeout_s`` from now and ``max_bytes``; raises :class:`EndpointFailure`."""
        deadline = time.monotonic() + timeout_s
        connection, prefix = self._connection(timeout_s)
        watchdog = _Watchdog(connection, deadline)
        try:
            payload = None if body is None else json.dumps(body, allow_nan=False).encode("utf-8")
            sent = {
                "User-Agent": USER_AGENT,
                "Accept": "application/json, text/event-stream",
                "Connection": "close",  # one request per connection: nothing of one answer lingers into the next
                **headers,
            }
            if payload is not None:
                sent["Content-Type"] = "application/json"
            try:
                connection.request(
                    "GET" if payload is None else "POST", prefix + self.path + path, body=payload, headers=sent
                )
                response = connection.getresponse()
            except (OSError, http.client.HTTPException, ValueError) as exc:
                raise _problem(exc, watchdog) from None
            reader = _Response(response, deadline, max_bytes, watchdog)
            if response.status != 200:
                raise _status_failure(response.status, response.getheader("Location"), reader.error_message())
            length = response.getheader("Content-Length")
            if length is not None and length.strip().isdigit() and int(length) > max_bytes:
                raise EndpointFailure(f"announced a body of {int(length)} bytes, more than the limit of {max_bytes}")
            yield reader
        finally:
            watchdog.cancel()
            connection.close()


class _Response:
    """The body of a 200 answer, read in chunks against the deadline and the size cap."""

    def __init__(
        self, response: http.client.HTTPResponse, deadline: float, max_bytes: int, watchdog: _Watchdog
    ) -> None:
        self._response = response
        self._deadline = deadline
        self._max_bytes = max_bytes
        self._watchdog = watchdog
        self.read_bytes = 0
        self.content_type = response.getheader("Content-Type") or ""

    def chunks(self, limit: int | None = None) -> Iterator[bytes]:
        """The body's bytes as they come; an :class:`EndpointFailure` past the deadline or the cap."""
        limit = self._max_bytes if limit is None else limit
        while True:
            if time.monotonic() > self._deadline or self._watchdog.fired:
                raise EndpointTimeout("deadline")
            try:
                chunk = self._response.read1(READ_CHUNK)
            except (OSError, http.client.HTTPException, ValueError) as exc:  # ValueError: a bad chunk size
                raise _problem(exc, self._watchdog) from None
            if not chunk:
                if self._watchdog.fired:
                    raise EndpointTimeout("deadline")
                return
            self.read_bytes += len(chunk)
            if self.read_bytes > limit:
                raise EndpointFailure(f"sent more than {limit} bytes; the rest was not read")
            yield chunk

    def read(self) -> bytes:
        return b"".join(self.chunks())

    def error_message(self) -> str:
        """The message of an error answer's body (JSON ``error.message``, ``message`` or ``detail``, else its
        first line), as plain text; at most :data:`MAX_ERROR_BYTES` of it are read."""
        try:
            data = b"".join(self.chunks(MAX_ERROR_BYTES))
        except (EndpointFailure, OSError, http.client.HTTPException):
            return ""
        try:
            parsed = strict_json(data)
        except ValueError:
            parsed = None
        message: Any = None
        if isinstance(parsed, dict):
            error = parsed.get("error")
            message = (
                error.get("message")
                if isinstance(error, dict)
                else error or parsed.get("message") or parsed.get("detail")
            )
        if not isinstance(message, str):
            text = data.decode("utf-8", "replace").strip()
            message = text.splitlines()[0] if text else ""
        return plain_text(message, 200) or ""

    def events(self) -> Iterator[Any]:
        """The JSON of each server-sent event's ``data`` (strict JSON, each event at most
        :data:`MAX_EVENT_BYTES`) until ``[DONE]`` or the end of the body."""
        buffer = b""
        data: list[bytes] = []
        for chunk in self.chunks():
            buffer += chunk
            while True:
                end = buffer.find(b"\n")
                if end < 0:
                    break
                line, buffer = buffer[:end].rstrip(b"\r"), buffer[end + 1 :]
                if line == b"":
                    if data:
                        joined = b"\n".join(data)
                        data = []
                        if joined.strip() == b"[DONE]":
                            return
                        yield strict_json(joined)
                elif line.startswith(b"data:"):
                    data.append(line[5:].removeprefix(b" "))
                    if sum(map(len, data)) > MAX_EVENT_BYTES:
                        raise EndpointFailure(f"sent an event of more than {MAX_EVENT_BYTES} bytes")
            if len(buffer) > MAX_EVENT_BYTES:
                raise EndpointFailure(f"sent an event of more than {MAX_EVENT_BYTES} bytes")
        if data and b"\n".join(data).strip() != b"[DONE]":
            yield strict_json(b"\n".join(data))


def _status_failure(status: int, location: str | None, message: str) -> EndpointStatus:
    if 300 <= status < 400:
        target = plain_text(location or "", 200) or "nowhere"
        return EndpointStatus(
            status, f"a redirect to {target}; laenet follows no redirect (give the final URL as --base-url)"
        )
    return EndpointStatus(status, message or "no message")


def _problem(exc: BaseException, watchdog: _Watchdog) -> EndpointFailure:
    """What a failed read or write means: the deadline (the watchdog shut the socket), a connection refused
    or cut (asking again may help), or an answer that breaks HTTP itself (no retry)."""
    if watchdog.fired or isinstance(exc, TimeoutError):
        return EndpointTimeout("deadline")
    reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc) or type(exc).__name__
    text = plain_text(f"{type(exc).__name__}: {reason}", 200) or type(exc).__name__
    if isinstance(exc, OSError):  # refused, reset, or closed before answering (RemoteDisconnected)
        return EndpointFailure(text, retry=True)
    return EndpointFailure(f"gave a malformed HTTP answer ({text})")
