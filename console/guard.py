"""Same-origin by default: a Host allow-list and Origin checks in front of the whole app.

A page on another site can make the browser send requests here: with a foreign ``Host``
(DNS rebinding: ``evil.com`` resolving to 127.0.0.1) it could read everything, and with a
foreign ``Origin`` it could open the live WebSocket or post commands. So, as ASGI middleware:

* every request and WebSocket must name an allowed host (the bound host, ``localhost``,
  ``127.0.0.1``, ``::1`` and any ``--allow-host``), else 400 (a WebSocket is refused, 403);
* a WebSocket, and every request that changes state (any method but GET/HEAD/OPTIONS),
  that sends an ``Origin`` must come from this very origin, else 403. Clients that send no
  Origin (``curl``, a foot pedal, a script) are not browsers and pass.

``POST /api/pause`` is the exception: a pause always holds (IEC 62443-3-3: nothing may
hinder an emergency stop; refusing one is the unsafe side, holding the safe one). A pause
that fails these checks still goes through, with what was wrong in
``scope["state"]["guard_problem"]`` and which check it failed (``"foreign host"`` or
``"cross-origin"``) in ``scope["state"]["guard_failed"]``: the API logs the caller as such,
and coalesces its repeats apart from those of the same address that passed, so a foreign
page can hold the robot (as a bystander's hand on the e-stop could) but neither pass for
the operator in the log nor fill it.

viser's own server (the 3D view) has no hook for this, so :func:`guard_viser` wraps the
``process_request`` viser hands to ``websockets`` while it binds: the same checks, for its
page and its WebSocket.
"""

from __future__ import annotations

import contextlib
import json
import threading
from dataclasses import dataclass
from typing import Any, Awaitable, Callable, Iterable, Iterator, Literal
from urllib.parse import urlsplit

Scope = dict[str, Any]
ASGIApp = Callable[[Scope, Callable[[], Awaitable[dict]], Callable[[dict], Awaitable[None]]], Awaitable[None]]

ALWAYS_ALLOWED = ("localhost", "127.0.0.1", "::1")
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
PAUSE_PATH = "/api/pause"


def _hostname(netloc: str) -> str | None:
    """'Example.com:8000' -> 'example.com', '[::1]:80' -> '::1'; None if malformed."""
    try:
        return urlsplit("//" + netloc).hostname
    except ValueError:
        return None


def allowed_hosts(hosts: Iterable[str]) -> frozenset[str]:
    return frozenset(h.lower().strip("[]") for h in (*ALWAYS_ALLOWED, *hosts) if h)


@dataclass(frozen=True)
class Problem:
    """A check a request failed: which (``failed``) and what was wrong (``message``)."""

    failed: Literal["foreign host", "cross-origin"]
    message: str

    @property
    def status(self) -> int:
        return 400 if self.failed == "foreign host" else 403

    @property
    def error(self) -> str:
        return "bad_host" if self.failed == "foreign host" else "cross_origin"


def check(allowed: frozenset[str], host: str, origin: str | None, changes: bool) -> Problem | None:
    """What is wrong with a request's ``Host`` and ``Origin`` (None if nothing); ``changes``:
    a WebSocket or a state-changing request (the Origin is checked only for those)."""
    name = _hostname(host)
    if name is None or name not in allowed:
        return Problem("foreign host", f"host {host[:100]!r} is not this console "
                                       f"(allowed: {', '.join(sorted(allowed))})")
    if origin is not None and changes:
        try:
            o = urlsplit(origin)
            same = o.scheme in ("http", "https", "ws", "wss") and o.netloc.lower() == host.lower()
        except ValueError:
            same = False
        if not same:
            return Problem("cross-origin", f"cross-origin request from {origin[:100]!r} refused")
    return None


class SameOrigin:
    """The checks above, for one app; ``hosts`` are the allowed host names (no ports)."""

    def __init__(self, app: ASGIApp, hosts: Iterable[str]) -> None:
        self.app = app
        self.hosts = allowed_hosts(hosts)

    def problem(self, scope: Scope) -> Problem | None:
        """What is wrong with this request's Host or Origin (None if nothing)."""
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        changes = scope["type"] == "websocket" or scope.get("method", "GET") not in SAFE_METHODS
        return check(self.hosts, headers.get("host", ""), headers.get("origin"), changes)

    async def __call__(self, scope: Scope, receive: Callable, send: Callable) -> None:
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        problem = self.problem(scope)
        if problem is None:
            return await self.app(scope, receive, send)
        if scope["type"] == "http" and scope.get("method") == "POST" and scope.get("path") == PAUSE_PATH:
            state = scope.setdefault("state", {})
            state["guard_problem"], state["guard_failed"] = problem.message, problem.failed
            return await self.app(scope, receive, send)
        if scope["type"] == "websocket":
            await receive()  # websocket.connect
            await send({"type": "websocket.close", "code": 1008, "reason": problem.message[:120]})
            return
        body = json.dumps({"detail": {"error": problem.error, "message": problem.message}}).encode()
        await send({"type": "http.response.start", "status": problem.status,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})


_VISER_LOCK = threading.Lock()


@contextlib.contextmanager
def guard_viser(hosts: Iterable[str]) -> Iterator[None]:
    """While viser binds its server inside this block, every HTTP request and WebSocket
    handshake it gets is first checked as above (403 with the reason if it fails).

    viser (1.1) builds its ``websockets.asyncio.server.serve`` in ``ViserServer()``, which
    returns once the port is bound; the wrapper is in place only for that call."""
    import websockets.asyncio.server as ws_server

    allowed = allowed_hosts(hosts)
    real = ws_server.serve

    def serve(handler: Any, *args: Any, process_request: Any = None, **kw: Any) -> Any:
        def checked(connection: Any, request: Any) -> Any:
            upgrade = request.headers.get("Upgrade", "").lower() == "websocket"
            problem = check(allowed, request.headers.get("Host", ""), request.headers.get("Origin"), upgrade)
            if problem is not None:
                return connection.respond(403, problem.message + "\n")
            return process_request(connection, request) if process_request is not None else None

        return real(handler, *args, process_request=checked, **kw)

    with _VISER_LOCK:
        ws_server.serve = serve
        try:
            yield
        finally:
            ws_server.serve = real
