"""Starting viser's web server safely: host and port checked first, oversized requests answered with a 4xx.

viser binds in a background thread and reports nothing when that fails: a port out of range kills the
thread with a traceback and the constructor waits forever; a host that is not an address of this machine
makes it try 1,000 ports in silence and then wait forever; a busy port silently moves to the next one.
So the viewer checks the host and the port itself, *before* anything starts (:func:`check_bind`), starts
the server with a deadline (:func:`start_viser`), and says when it serves on another port than asked.

Oversized requests: viser serves its page from the ``process_request`` hook of the websockets server.
A path segment longer than the file system allows made that hook raise (HTTP 500), and a request line or
header longer than websockets' 8 kB parser limit dropped the connection without any answer. The parser
limits are raised through websockets' own settings (the values its ``WEBSOCKETS_MAX_LINE_LENGTH`` /
``WEBSOCKETS_MAX_NUM_HEADERS`` environment variables set), and viser's hook is wrapped with a guard that
answers 414 (URI too long) or 431 (header fields too large) below those limits, so every request up to
the parser's limits gets a proper 4xx. The wrapper is installed on ``websockets.asyncio.server.serve`` and
applies only to the call made by viser's server; viser's files are untouched.
"""

from __future__ import annotations

import functools
import http
import ipaddress
import logging
import re
import socket
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any
from urllib.parse import unquote

import viser
import websockets.asyncio.server as ws_server
from websockets import http11
from websockets.datastructures import Headers
from websockets.http11 import Response

from corepp.errors import CoreppError

PORT_MAX = 65535


@dataclass(frozen=True)
class HttpLimits:
    """What one HTTP request to the viewer may be (the page itself needs far less).

    Attributes:
        max_target_bytes: Longest request target (path and query); longer gets 414.
        max_segment_bytes: Longest path segment (a file name: 255 bytes on Linux); longer gets 414.
        max_header_bytes: Largest sum of header names and values; larger gets 431.
        parser_line_bytes: websockets' longest request or header line (default 8 kB); lines up to this
            are parsed and answered with a 4xx, longer ones still drop the connection (that is the bound
            on what one connection can make the server buffer).
        parser_num_headers: websockets' most headers per request (default 128).
    """

    max_target_bytes: int = 4096
    max_segment_bytes: int = 255
    max_header_bytes: int = 16_384
    parser_line_bytes: int = 262_144
    parser_num_headers: int = 256


LIMITS = HttpLimits()


# ---------------------------------------------------------------------------------------------- host and port
def check_port(port: int) -> None:
    """Raise CoreppError naming ``--port`` when ``port`` cannot be a TCP port (0 = any free port)."""
    if not 0 <= int(port) <= PORT_MAX:
        raise CoreppError(f"--port {port}: must be between 0 and {PORT_MAX} (0 = any free port)")


def _resolve(host: str, timeout_s: float) -> list[tuple[int, tuple]]:
    """``getaddrinfo(host)`` with a deadline (a name lookup without a reachable DNS server can take minutes)."""
    out: dict[str, Any] = {}

    def run() -> None:
        try:
            out["infos"] = socket.getaddrinfo(host, None, type=socket.SOCK_STREAM)
        except OSError as err:
            out["error"] = err

    t = threading.Thread(target=run, name="corepp-resolve", daemon=True)
    t.start()
    t.join(timeout_s)
    if t.is_alive():
        raise CoreppError(f"--host {host}: name lookup did not answer within {timeout_s:g} s")
    if "error" in out:
        err = out["error"]
        raise CoreppError(f"--host {host}: not an address or a known host name "
                          f"({getattr(err, 'strerror', None) or err})")
    return [(family, sockaddr) for family, _, _, _, sockaddr in out["infos"]]


def check_host(host: str, *, resolve_timeout_s: float = 5.0) -> None:
    """Raise CoreppError naming ``--host`` unless ``host`` is an address (or name) of this machine.

    A dotted number that is not an IPv4 address (``999.1.1.1``) is refused at once instead of being
    looked up as a name; a name is resolved with a deadline; then each address is test-bound (port 0), so
    an address of another machine is refused here and not by viser's silent retry loop.
    """
    if not host or host != host.strip():
        raise CoreppError(f"--host {host!r}: empty or padded with spaces")
    if re.fullmatch(r"[0-9.]+", host):
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            raise CoreppError(f"--host {host}: not a valid IPv4 address (four numbers 0-255)") from None
    infos = _resolve(host, resolve_timeout_s)
    errors = []
    for family, sockaddr in infos:
        with socket.socket(family, socket.SOCK_STREAM) as s:
            try:
                s.bind((sockaddr[0], 0, *sockaddr[2:]))
                return
            except OSError as err:
                errors.append(err.strerror or str(err))
    raise CoreppError(f"--host {host}: not an address of this machine ({errors[0] if errors else 'no address'})")


def port_problem(host: str, port: int) -> str | None:
    """Why ``port`` on ``host`` cannot be bound now (None when it can, or for port 0)."""
    if port == 0:
        return None
    for family, sockaddr in _resolve(host, 5.0)[:1]:
        with socket.socket(family, socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as asyncio's server binds
            try:
                s.bind((sockaddr[0], port, *sockaddr[2:]))
            except OSError as err:
                return "in use" if err.errno == 98 else (err.strerror or str(err))
    return None


def check_bind(host: str, port: int) -> None:
    """Both checks, port first (no name lookup for a port that can never work)."""
    check_port(port)
    check_host(host)


# ---------------------------------------------------------------------------------------------- oversized requests
def _reject(status: http.HTTPStatus, text: str):
    body = f"{status.value} {status.phrase}: {text}\n".encode()
    return Response(status.value, status.phrase, Headers({"Content-Type": "text/plain; charset=utf-8",
                                                          "Content-Length": str(len(body)),
                                                          "Connection": "close"}), body)


def request_problem(path: str, headers: Any, limits: HttpLimits = LIMITS):
    """The 4xx response for an oversized request, or None when it is within ``limits``."""
    if len(path.encode("utf-8", "surrogateescape")) > limits.max_target_bytes:
        return _reject(http.HTTPStatus.REQUEST_URI_TOO_LONG, f"the request target is longer than "
                       f"{limits.max_target_bytes} bytes")
    for segment in unquote(path.partition("?")[0]).split("/"):
        if len(segment.encode("utf-8", "surrogateescape")) > limits.max_segment_bytes:
            return _reject(http.HTTPStatus.REQUEST_URI_TOO_LONG, f"a path segment is longer than "
                           f"{limits.max_segment_bytes} bytes")
    size = sum(len(k) + len(v) for k, v in headers.raw_items())
    if size > limits.max_header_bytes:
        return _reject(http.HTTPStatus.REQUEST_HEADER_FIELDS_TOO_LARGE, f"the headers are larger than "
                       f"{limits.max_header_bytes} bytes")
    return None


def guard_process_request(inner: Callable | None, limits: HttpLimits = LIMITS) -> Callable:
    """``inner`` (viser's page server) behind the size checks; an OSError in it (a name the file system
    refuses) is a 404, not a 500."""

    def guarded(connection, request):
        problem = request_problem(request.path, request.headers, limits)
        if problem is not None:
            return problem
        if inner is None:
            return None
        try:
            return inner(connection, request)
        except OSError:
            return _reject(http.HTTPStatus.NOT_FOUND, "no such file")

    return guarded


class _OversizedRequestFilter(logging.Filter):
    """Turns websockets' traceback for a request beyond the parser's limits (dropped without an answer)
    into one line: it is a client's doing, not a server error."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        cause = getattr(exc, "__cause__", None)
        if record.getMessage() == "opening handshake failed" and type(cause).__name__ == "SecurityError":
            record.msg, record.args, record.exc_info, record.exc_text = (
                f"corepp-viewer: dropped an oversized request ({cause})", (), None, None)
            record.levelno, record.levelname = logging.WARNING, "WARNING"
        return True


_install_lock = threading.Lock()


def install_http_guard(limits: HttpLimits = LIMITS) -> None:
    """Wrap viser's ``process_request`` hook and raise websockets' parser limits (idempotent)."""
    with _install_lock:
        http11.MAX_LINE_LENGTH = max(http11.MAX_LINE_LENGTH, limits.parser_line_bytes)
        http11.MAX_NUM_HEADERS = max(http11.MAX_NUM_HEADERS, limits.parser_num_headers)
        if getattr(ws_server.serve, "_corepp_guard", False):
            return
        logging.getLogger("websockets.server").addFilter(_OversizedRequestFilter())
        original = ws_server.serve

        @functools.wraps(original)
        def serve(handler, *args, **kwargs):
            if getattr(handler, "__module__", "").startswith("viser."):
                kwargs["process_request"] = guard_process_request(kwargs.get("process_request"), limits)
            return original(handler, *args, **kwargs)

        serve._corepp_guard = True  # type: ignore[attr-defined]
        ws_server.serve = serve  # type: ignore[assignment, misc]  # websockets declares serve a class; a wrapper stands in


# ---------------------------------------------------------------------------------------------- the server
def start_viser(host: str, port: int, *, timeout_s: float = 30.0, **kwargs: Any):
    """``viser.ViserServer(host, port, **kwargs)`` after :func:`check_bind`, guarded and with a deadline.

    Raises:
        CoreppError: A bad host or port, or the server did not bind within ``timeout_s``.
    """
    check_bind(host, port)
    install_http_guard()
    out: dict[str, Any] = {}

    def run() -> None:
        try:
            out["server"] = viser.ViserServer(host=host, port=port, **kwargs)
        except Exception as err:  # noqa: BLE001 - reported below as one line
            out["error"] = err

    t = threading.Thread(target=run, name="corepp-viser-start", daemon=True)
    t.start()
    t.join(timeout_s)
    if "server" in out:
        return out["server"]
    why = f"{type(out['error']).__name__}: {out['error']}" if "error" in out else f"no answer within {timeout_s:g} s"
    raise CoreppError(f"--host {host} --port {port}: the web server did not start ({why})")
