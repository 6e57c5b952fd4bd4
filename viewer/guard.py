"""Who may talk to the viewer: its own page only, and beyond loopback only with a token.

Every HTTP request and WebSocket handshake that reaches the Viser server passes `Guard.check` first:

- The Host header must name this server: on loopback only a loopback name (so a page on another site cannot
  reach it through DNS rebinding).
- A WebSocket handshake must come from the viewer's own page: its Origin must be the origin the request was sent
  to. Another web page open in the same browser, or a script sending `Origin: http://evil.example`, is refused
  before any data is sent.
- Bound beyond loopback, every request needs a token: the URL that `msbot view` prints carries `?token=...`,
  which the first request turns into an HttpOnly, SameSite=Strict cookie. Each annotator gets a token of their own,
  so the viewer knows who saves (`annotator_of`).

Viser has no hook for this, so `guarding` wraps the one `websockets` call it makes to start serving, and binds the
check to the server started inside it; several viewers (and plain Viser servers) can run in one process.
"""
from __future__ import annotations

import hmac
import http
import secrets
import threading
from contextlib import contextmanager
from dataclasses import dataclass, field
from http.cookies import SimpleCookie
from urllib.parse import parse_qs, urlsplit

from websockets.datastructures import Headers
from websockets.http11 import Response

COOKIE = "msbot_viewer_token"
LOOPBACK_NAMES = ("127.0.0.1", "localhost", "::1", "[::1]")



@dataclass
class Guard:
    loopback: bool
    tokens: dict[str, str] = field(default_factory=dict)   # token -> annotator
    refused: int = 0                                        # requests turned away (for tests and the log)
    bound: bool = False                                     # a server serves behind this guard

    @classmethod
    def for_annotators(cls, loopback: bool, annotators: list[str]) -> "Guard":
        return cls(loopback, {} if loopback else {secrets.token_urlsafe(24): a for a in annotators})

    def token_of(self, annotator: str) -> str | None:
        return next((t for t, a in self.tokens.items() if a == annotator), None)

    def annotator_of(self, headers) -> str | None:
        """The annotator whose token this request carries (None on loopback, where no token is used)."""
        token = _cookie(headers)
        return self._valid(token)

    def _valid(self, token: str | None) -> str | None:
        if not token:
            return None
        for t, who in self.tokens.items():
            if hmac.compare_digest(t, token):
                return who
        return None

    def check(self, request) -> Response | None:
        """None lets the request through; a Response refuses it (or, for ?token=, sets the cookie)."""
        headers = request.headers
        hosts = headers.get_all("Host")
        if len(hosts) != 1 or len(headers.get_all("Origin")) > 1:
            return self._refuse(http.HTTPStatus.BAD_REQUEST, "one Host header (and at most one Origin) expected")
        host = hosts[0]
        hostname = urlsplit(f"//{host}").hostname or ""
        if self.loopback and hostname not in LOOPBACK_NAMES and f"[{hostname}]" not in LOOPBACK_NAMES:
            return self._refuse(http.HTTPStatus.FORBIDDEN, f"this viewer serves loopback only, not {host!r}")
        is_ws = headers.get("Upgrade", "").lower() == "websocket"
        if is_ws:
            origin = headers.get("Origin")
            if origin is None or urlsplit(origin).netloc != host:
                return self._refuse(http.HTTPStatus.FORBIDDEN, "cross-origin connection refused")
        if self.loopback:
            return None
        if self._valid(_cookie(headers)):
            return None
        query = parse_qs(urlsplit(request.path).query)
        token = (query.get("token") or [None])[0]
        if not is_ws and self._valid(token):
            path = urlsplit(request.path).path or "/"
            return Response(http.HTTPStatus.FOUND, "Found", Headers({
                "Location": path, "Content-Length": "0", "Cache-Control": "no-store",
                "Set-Cookie": f"{COOKIE}={token}; HttpOnly; SameSite=Strict; Path=/"}), b"")
        return self._refuse(http.HTTPStatus.UNAUTHORIZED,
                            "this viewer needs its token: open the URL that `msbot view` printed")

    def _refuse(self, status: http.HTTPStatus, why: str) -> Response:
        self.refused += 1
        body = f"msbot view: {why}\n".encode()
        return Response(status, status.phrase, Headers({"Content-Type": "text/plain; charset=utf-8",
                                                         "Content-Length": str(len(body))}), body)


def _cookie(headers) -> str | None:
    raw = headers.get("Cookie")
    if not raw:
        return None
    c = SimpleCookie()
    try:
        c.load(raw)
    except Exception:
        return None
    return c[COOKIE].value if COOKIE in c else None


_starting = threading.Lock()
_starting_guard: list[Guard | None] = [None]   # the guard of the server being started (under _starting)


@contextmanager
def guarding(guard: Guard):
    """Start a Viser server inside this block to put `guard` in front of it: the check is bound to the server
    when it starts serving. Viser servers started elsewhere are left as they are."""
    _install()
    with _starting:
        _starting_guard[0] = guard
        try:
            yield
        finally:
            _starting_guard[0] = None
    if not guard.bound:   # never serve unguarded: Viser started serving outside the block (a changed Viser?)
        raise RuntimeError("the viewer's server started without its origin and token check")


def _install():
    """Wrap the one `websockets` call Viser makes to start serving (once per process)."""
    import viser.infra._infra as infra
    if getattr(infra.websockets, "_msbot_guarded", False):
        return
    real = infra.websockets
    real_serve = real.asyncio.server.serve

    def serve(handler, host, port, *args, process_request=None, **kwargs):
        guard = _starting_guard[0]   # the server starting now (ViserServer() waits until it serves)
        if guard is None:
            return real_serve(handler, host, port, *args, process_request=process_request, **kwargs)

        guard.bound = True

        def guarded(connection, request):
            refusal = guard.check(request)
            if refusal is not None:
                return refusal
            return process_request(connection, request) if process_request is not None else None
        return real_serve(handler, host, port, *args, process_request=guarded, **kwargs)

    infra.websockets = _Proxy(real, _msbot_guarded=True,
                              asyncio=_Proxy(real.asyncio, server=_Proxy(real.asyncio.server, serve=serve)))


class _Proxy:
    """A module with some names replaced; every other name is the module's own."""

    def __init__(self, real, **override):
        self._real, self._override = real, override

    def __getattr__(self, name):
        return self._override[name] if name in self._override else getattr(self._real, name)
