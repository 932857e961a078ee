"""The twin view's web server: the standard library's ThreadingHTTPServer, one thread per connection.

Routes (GET unless said):
    /                 the page (static/index.html; with a token, a session cookie is set for its assets)
    /static/NAME      the page's CSS and JS, from the package (no CDN: the page works offline)
    /api/state        the latest snapshot, JSON (the one the stream sent last, same seq)
    /api/scene        what does not change: workspace, limits, scale, machine
    /api/history      the plot samples of the last 30 s
    /api/events       the snapshots as server-sent events (text/event-stream), >= 10 per second
    POST /api/replay  playback control of a replayed log: {"action": "pause"|"play"|"seek"|"speed", ...}

Nothing here can reach the bus or a gateway: the sources only read. Safe by default: on a loopback address the
Host header must name it (no DNS rebinding); any other bind needs the token on every request and the stream
(?token=, an `Authorization: Bearer` or `X-Twin-Token` header, or the cookie the page gets). A bad request gets a
4xx with a one-line JSON reason, never a traceback; a stream whose page does not read is dropped by its socket's
timeout on its own thread, and only loses its own oldest events (hub.Subscriber).
"""

from __future__ import annotations

import hmac
import ipaddress
import json
import logging
import socket
import threading
from http import HTTPStatus
from http.cookies import CookieError, SimpleCookie
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any, Callable
from urllib.parse import parse_qs, urlsplit

from .hub import Hub

log = logging.getLogger("gateway.twin")

MAX_STREAMS = 16
MAX_BODY_BYTES = 4096
SOCKET_TIMEOUT_S = 10.0
"""A connection whose peer neither sends its request nor takes the stream for this long is closed."""
COOKIE = "lp19_twin_token"
STATIC_TYPES = {".html": "text/html; charset=utf-8", ".css": "text/css; charset=utf-8",
                ".js": "text/javascript; charset=utf-8", ".svg": "image/svg+xml"}
SECURITY_HEADERS = (
    ("X-Content-Type-Options", "nosniff"),
    ("Referrer-Policy", "no-referrer"),
    ("X-Frame-Options", "DENY"),
    ("Content-Security-Policy", "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
                                "connect-src 'self'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'"),
)


class RequestRefused(Exception):
    """A request answered with a 4xx: its status and a one-line reason."""

    def __init__(self, status: HTTPStatus, reason: str) -> None:
        super().__init__(reason)
        self.status = status
        self.reason = reason


def is_loopback(host: str) -> bool:
    """True for a loopback bind address (127.0.0.0/8, ::1, localhost): the only ones served without a token."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def static_files() -> dict[str, tuple[bytes, str]]:
    """The page's files from the package: URL path -> (content, content type)."""
    root = resources.files(__package__).joinpath("static")
    out = {}
    for entry in root.iterdir():
        suffix = "." + entry.name.rsplit(".", 1)[-1]
        if entry.is_file() and suffix in STATIC_TYPES:
            out[f"/static/{entry.name}"] = (entry.read_bytes(), STATIC_TYPES[suffix])
    if "/static/index.html" not in out:
        raise FileNotFoundError("gateway/twin_view/static/index.html: the page is missing from the package")
    out["/"] = out["/static/index.html"]
    return out


class TwinServer(ThreadingHTTPServer):
    """The HTTP server with the hub, the scene, the token and the playback control it serves."""

    daemon_threads = True
    allow_reuse_address = True
    request_queue_size = 32

    def __init__(self, bind: str, port: int, hub: Hub, scene: dict[str, Any], *, token: str | None = None,
                 control: Callable[[dict[str, Any]], dict[str, Any]] | None = None) -> None:
        if not is_loopback(bind) and not token:
            raise ValueError(f"--bind {bind}: not a loopback address, so a token is required")
        self.address_family = socket.AF_INET6 if ":" in bind else socket.AF_INET
        super().__init__((bind, port), TwinHandler)
        self.hub = hub
        self.scene_json = json.dumps(scene, allow_nan=False).encode()
        self.token = token
        self.control = control
        self.files = static_files()
        self.stopping = threading.Event()
        port = self.server_address[1]
        self.allowed_hosts = {f"{h}:{port}" for h in ("127.0.0.1", "localhost", "[::1]", bind)} | \
            ({"127.0.0.1", "localhost"} if port == 80 else set())

    @property
    def port(self) -> int:
        """The port it listens on (the one the OS chose for --port 0)."""
        return int(self.server_address[1])

    def url(self) -> str:
        """The address to open, with the token when one is needed."""
        host = self.server_address[0]
        host = f"[{host}]" if ":" in host else host
        return f"http://{host}:{self.port}/" + (f"?token={self.token}" if self.token else "")

    def shutdown(self) -> None:
        """Stop serving and end the streams."""
        self.stopping.set()
        super().shutdown()


class TwinHandler(BaseHTTPRequestHandler):
    """One connection: check Host and token, route, answer; errors as 4xx JSON, never a traceback."""

    server: TwinServer
    server_version = "lp19-twin"
    sys_version = ""
    protocol_version = "HTTP/1.0"
    timeout = SOCKET_TIMEOUT_S

    def __getattr__(self, name: str) -> Any:
        """Any HTTP method without a handler is refused with 405 (not the base class's 501)."""
        if name.startswith("do_"):
            return self._not_allowed
        raise AttributeError(name)

    def log_message(self, format: str, *args: Any) -> None:
        """Requests go to the debug log, not stderr."""
        log.debug("%s %s", self.address_string(), format % args)

    def _not_allowed(self) -> None:
        """405 for a method the server does not serve."""
        self._refuse(HTTPStatus.METHOD_NOT_ALLOWED, f"method {self.command} not allowed", allow="GET, HEAD, POST")

    def do_GET(self) -> None:
        """GET: the page, its files, the API, the stream."""
        self._guarded(self._get)

    def do_HEAD(self) -> None:
        """HEAD: like GET without the body (the stream excepted)."""
        self._guarded(self._get)

    def do_POST(self) -> None:
        """POST: playback control only."""
        self._guarded(self._post)

    def _guarded(self, route: Callable[[str, dict[str, list[str]]], None]) -> None:
        """Check the request, route it; a refusal is a 4xx, anything unexpected a one-line 500."""
        try:
            url = urlsplit(self.path)
            query = parse_qs(url.query, keep_blank_values=True)
            self._check_access(query)
            route(url.path, query)
        except RequestRefused as exc:
            self._refuse(exc.status, exc.reason)
        except (BrokenPipeError, ConnectionResetError, socket.timeout):
            self.close_connection = True
        except Exception as exc:         # a bug must not show a traceback to a client, nor kill the server
            log.error("twin: %s %s: %s: %s", self.command, self.path, type(exc).__name__, exc)
            try:
                self._refuse(HTTPStatus.INTERNAL_SERVER_ERROR, "internal error (logged by the viewer)")
            except OSError:
                self.close_connection = True

    def _check_access(self, query: dict[str, list[str]]) -> None:
        """Host header on a loopback bind without a token; the token on every request when there is one."""
        srv = self.server
        if srv.token is None:
            if self.headers.get("Host", "") not in srv.allowed_hosts:
                raise RequestRefused(HTTPStatus.FORBIDDEN, f"Host {self.headers.get('Host')!r} not served here "
                                                           f"(use http://127.0.0.1:{srv.port}/)")
            return
        given = self._given_token(query)
        if given is None or not hmac.compare_digest(given.encode(), srv.token.encode()):
            raise RequestRefused(HTTPStatus.FORBIDDEN if given else HTTPStatus.UNAUTHORIZED,
                                 "wrong access token" if given else
                                 "access token required: open the URL the viewer printed (…/?token=…)")

    def _given_token(self, query: dict[str, list[str]]) -> str | None:
        """The token the request carries: ?token=, a header, or the page's cookie."""
        if query.get("token"):
            return query["token"][0]
        auth = self.headers.get("Authorization", "")
        if auth.startswith("Bearer "):
            return auth[7:].strip()
        if self.headers.get("X-Twin-Token"):
            return self.headers["X-Twin-Token"].strip()
        try:
            cookie = SimpleCookie(self.headers.get("Cookie", ""))
        except CookieError:
            return None
        return cookie[COOKIE].value if COOKIE in cookie else None

    def _get(self, path: str, query: dict[str, list[str]]) -> None:
        """Route a GET or HEAD."""
        srv = self.server
        if path in srv.files:
            body, ctype = srv.files[path]
            cookie = None
            if path == "/" and srv.token is not None:
                cookie = f"{COOKIE}={srv.token}; HttpOnly; SameSite=Strict; Path=/"
            self._send(HTTPStatus.OK, body, ctype, cookie=cookie)
        elif path == "/api/state":
            self._send(HTTPStatus.OK, srv.hub.latest, "application/json")
        elif path == "/api/scene":
            self._send(HTTPStatus.OK, srv.scene_json, "application/json")
        elif path == "/api/history":
            self._send(HTTPStatus.OK, json.dumps({"samples": srv.hub.history()}, allow_nan=False).encode(),
                       "application/json")
        elif path == "/api/events":
            if self.command == "HEAD":
                raise RequestRefused(HTTPStatus.METHOD_NOT_ALLOWED, "HEAD on the event stream: use GET")
            self._stream()
        elif path == "/api/replay":
            raise RequestRefused(HTTPStatus.METHOD_NOT_ALLOWED, "/api/replay takes POST with a JSON body")
        elif path == "/favicon.ico":
            self._send(HTTPStatus.NO_CONTENT, b"", "image/x-icon")
        else:
            raise RequestRefused(HTTPStatus.NOT_FOUND, f"no such page: {path}")

    def _post(self, path: str, query: dict[str, list[str]]) -> None:
        """Route a POST: /api/replay alone, with a small JSON object."""
        if path != "/api/replay":
            if path in self.server.files or path.startswith("/api/"):
                raise RequestRefused(HTTPStatus.METHOD_NOT_ALLOWED, f"{path} is read-only (GET)")
            raise RequestRefused(HTTPStatus.NOT_FOUND, f"no such page: {path}")
        origin = self.headers.get("Origin")
        if origin is not None and urlsplit(origin).netloc != self.headers.get("Host"):
            raise RequestRefused(HTTPStatus.FORBIDDEN, f"Origin {origin!r} is not this viewer")
        if self.headers.get_content_type() != "application/json":
            raise RequestRefused(HTTPStatus.UNSUPPORTED_MEDIA_TYPE,
                                 "/api/replay: Content-Type must be application/json")
        length = self.headers.get("Content-Length")
        if length is None or not length.isdigit():
            raise RequestRefused(HTTPStatus.LENGTH_REQUIRED, "/api/replay: Content-Length required")
        if int(length) > MAX_BODY_BYTES:
            raise RequestRefused(HTTPStatus.REQUEST_ENTITY_TOO_LARGE, f"/api/replay: body over {MAX_BODY_BYTES} bytes")
        raw = self.rfile.read(int(length))
        try:
            body = json.loads(raw)
        except (ValueError, UnicodeDecodeError) as exc:
            raise RequestRefused(HTTPStatus.BAD_REQUEST, f"/api/replay: body is not JSON: {exc}") from None
        if not isinstance(body, dict):
            raise RequestRefused(HTTPStatus.BAD_REQUEST, "/api/replay: body must be a JSON object")
        if self.server.control is None:
            raise RequestRefused(HTTPStatus.CONFLICT, "/api/replay: the viewer follows a live bus, there is no "
                                                      "playback to control")
        try:
            status = self.server.control(body)
        except ValueError as exc:
            raise RequestRefused(HTTPStatus.BAD_REQUEST, f"/api/replay: {exc}") from None
        self._send(HTTPStatus.OK, json.dumps(status).encode(), "application/json")

    def _stream(self) -> None:
        """The server-sent event stream: the latest snapshot at once, then every one published."""
        hub = self.server.hub
        if hub.subscribers >= MAX_STREAMS:
            raise RequestRefused(HTTPStatus.TOO_MANY_REQUESTS, f"already {MAX_STREAMS} open streams")
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self._security_headers()
        self.end_headers()
        sub = hub.subscribe()
        self.close_connection = True
        try:
            self.wfile.write(b"retry: 1000\n\n")
            while not self.server.stopping.is_set() and not sub.closed:
                events = sub.take(1.0)
                self.wfile.write(b"".join(events) if events else b": keep-alive\n\n")
        except (BrokenPipeError, ConnectionResetError, socket.timeout, OSError):
            pass
        finally:
            hub.unsubscribe(sub)

    def _security_headers(self) -> None:
        """The headers every answer carries."""
        for k, v in SECURITY_HEADERS:
            self.send_header(k, v)

    def _send(self, status: HTTPStatus, body: bytes, ctype: str, *, cookie: str | None = None,
              allow: str | None = None) -> None:
        """One complete answer (Set-Cookie and Allow where given)."""
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        if cookie:
            self.send_header("Set-Cookie", cookie)
        if allow:
            self.send_header("Allow", allow)
        self._security_headers()
        self.end_headers()
        if self.command != "HEAD" and body:
            self.wfile.write(body)

    def _refuse(self, status: HTTPStatus, reason: str, *, allow: str | None = None) -> None:
        """A 4xx (or the 500 of a bug) with a one-line JSON reason."""
        body = json.dumps({"error": reason, "status": int(status)}).encode()
        self._send(status, body, "application/json", allow=allow)

    def send_error(self, code: int, message: str | None = None, explain: str | None = None) -> None:
        """The base class's own refusals (a malformed request line, an unknown method) as one-line JSON."""
        self.close_connection = True
        try:
            status = HTTPStatus(code)
        except ValueError:
            status = HTTPStatus.BAD_REQUEST
        if status == HTTPStatus.NOT_IMPLEMENTED:
            status = HTTPStatus.METHOD_NOT_ALLOWED
        if not getattr(self, "command", None):
            self.command = "GET"
        if getattr(self, "request_version", "HTTP/0.9") == "HTTP/0.9":
            self.request_version = "HTTP/1.0"           # a line that did not parse still gets a status line
        self._refuse(status, message or status.phrase)
