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
hinder an emergency stop). A pause that fails these checks still goes through, with what
was wrong in ``scope["state"]["guard_problem"]`` for the log.
"""

from __future__ import annotations

import json
from typing import Any, Awaitable, Callable, Iterable
from urllib.parse import urlsplit

Scope = dict[str, Any]
ASGIApp = Callable[[Scope, Callable[[], Awaitable[dict]], Callable[[dict], Awaitable[None]]], Awaitable[None]]

ALWAYS_ALLOWED = ("localhost", "127.0.0.1", "::1")
_SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
PAUSE_PATH = "/api/pause"


def _hostname(netloc: str) -> str | None:
    """'Example.com:8000' -> 'example.com', '[::1]:80' -> '::1'; None if malformed."""
    try:
        return urlsplit("//" + netloc).hostname
    except ValueError:
        return None


class SameOrigin:
    """The checks above, for one app; ``hosts`` are the allowed host names (no ports)."""

    def __init__(self, app: ASGIApp, hosts: Iterable[str]) -> None:
        self.app = app
        self.hosts = frozenset(h.lower().strip("[]") for h in (*ALWAYS_ALLOWED, *hosts) if h)

    def problem(self, scope: Scope) -> str:
        """What is wrong with this request's Host or Origin ('' if nothing)."""
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        host = headers.get("host", "")
        name = _hostname(host)
        if name is None or name not in self.hosts:
            return f"host {host[:100]!r} is not this console (allowed: {', '.join(sorted(self.hosts))})"
        origin = headers.get("origin")
        changes = scope["type"] == "websocket" or scope.get("method", "GET") not in _SAFE_METHODS
        if origin is not None and changes:
            try:
                o = urlsplit(origin)
                same = o.scheme in ("http", "https", "ws", "wss") and o.netloc.lower() == host.lower()
            except ValueError:
                same = False
            if not same:
                return f"cross-origin request from {origin[:100]!r} refused"
        return ""

    async def __call__(self, scope: Scope, receive: Callable, send: Callable) -> None:
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        problem = self.problem(scope)
        if not problem:
            return await self.app(scope, receive, send)
        if scope["type"] == "http" and scope.get("method") == "POST" and scope.get("path") == PAUSE_PATH:
            scope.setdefault("state", {})["guard_problem"] = problem
            return await self.app(scope, receive, send)
        if scope["type"] == "websocket":
            await receive()  # websocket.connect
            await send({"type": "websocket.close", "code": 1008, "reason": problem[:120]})
            return
        status = 400 if problem.startswith("host") else 403
        body = json.dumps({"detail": {"error": "bad_host" if status == 400 else "cross_origin",
                                      "message": problem}}).encode()
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})
