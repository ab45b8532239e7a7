"""REST + WebSocket API of the console (documented at ``/docs`` and ``/openapi.json``).

Reads (status, events, metrics) are open to anyone who can reach the port from an allowed
host (:mod:`console.guard`: Host allow-list, same-origin checks). Every control call needs
``Authorization: Bearer <operator token>``, checked before the body is read (401 before any
422), except **pause**, which anyone may send (IEC 62443-3-3: logins must not hinder
emergency actions): whatever its body, content type, Host or Origin, it holds the robot
first and then reports what it could not read; it is logged with the server's own
description of the caller and whether the token was shown. Request bodies are strict
pydantic models (no unknown keys, no NaN/Infinity, no "5" for a number, no true for one), so
bad input is a 422 that changes nothing. A command the run cannot take now is a 409 with
the reason, before any effect; a wrong method is a 405; an unknown command a 404 naming the
known ones. The bearer token is never sent automatically by a browser, so control calls are
not open to cross-site request forgery. A replay (``console.playback``) has no robot: every
control call and pause answers 409 ``read_only`` before anything else.
"""

from __future__ import annotations

import asyncio
import csv
import hmac
import inspect
import io
import json
from dataclasses import dataclass
from typing import Annotated, Any, Callable, Literal

from fastapi import APIRouter, Depends, FastAPI, HTTPException, Query, Request, Security, WebSocket
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.routing import APIRoute
from fastapi.security import HTTPBearer
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.websockets import WebSocketDisconnect

from console.guard import PAUSE_PATH, SAFE_METHODS
from console.session import CommandRejected, Request as SessionRequest, SeenApproval, Session, SetSpeed
from console.store import StoreError
from core.control import machine as m
from core.events import ERROR_TYPES

_bearer = HTTPBearer(auto_error=False, description="the operator token printed by `stitch demo`")
MAX_PAUSE_BODY = 4096  # bytes of a pause body read at most (after the hold)


def _whole_number(v: Any) -> Any:
    """JSON has one number type: ``3.0`` is the integer 3 (JSON Schema agrees); ``true`` and
    ``"3"`` stay wrong (strict)."""
    if isinstance(v, float) and not isinstance(v, bool) and v.is_integer():
        return int(v)
    return v


WholeNumber = Annotated[int, BeforeValidator(_whole_number)]


class _Body(BaseModel):
    """Strict request body: unknown keys, NaN/Infinity and coerced types are rejected (422)."""

    model_config = ConfigDict(strict=True, extra="forbid", allow_inf_nan=False,
                              str_strip_whitespace=True)


Operator = Annotated[
    str, Field(min_length=1, max_length=64, pattern=r"^[\w .@-]+$", description="who acts")
]


class ApproveRequest(_Body):
    run_id: str = Field(max_length=64, pattern=r"^[\w.-]+$", description="the run shown (status run_id)")
    suture: WholeNumber = Field(ge=1, le=1000, description="the suture shown, 1-based (status suture)")
    suture_hash: str = Field(
        pattern=r"^[0-9a-f]{8,128}$", description="that suture's own plan hash (status plan.suture_hash)"
    )
    status_seq: WholeNumber = Field(ge=0, le=2**53 - 1, description="last_seq of the status the surgeon reviewed")
    operator: Operator = "operator"


class PauseRequest(_Body):
    source: str = Field("api", min_length=1, max_length=64, pattern=r"^[\w .:@-]+$",
                        description="what the caller calls itself (logged beside the server's "
                                    "own description of the caller)")


class OperatorRequest(_Body):
    operator: Operator = "operator"


class HandBackRequest(_Body):
    operator: Operator = "operator"
    error_type: Literal[ERROR_TYPES] = Field(  # type: ignore[valid-type]
        description="(A)lignment, (T)hread, (I)nsertion or (M)issed grasp"
    )
    note: str = Field("", max_length=500)
    choice: Literal[m.HANDBACK_CHOICES] = Field(  # type: ignore[valid-type]
        description="retry the current step, it was done by hand (go on with the next step), "
        "skip this suture (not placed), or end the trial"
    )


class SpeedRequest(_Body):
    factor: float = Field(ge=0.1, le=20.0, description="simulated seconds per wall second")


class ErrorDetail(BaseModel):
    error: str = Field(description="a stable code: unauthorized, wrong_state, plan_changed, ...")
    message: str = Field(description="for people")
    model_config = ConfigDict(extra="allow")


class ErrorReply(BaseModel):
    detail: ErrorDetail


class CommandReply(BaseModel):
    ok: bool
    phase: str | None = None
    seq: int | None = Field(None, description="the last log record the command wrote")
    message: str
    model_config = ConfigDict(extra="allow")


class PauseReply(BaseModel):
    ok: bool
    held: bool = Field(description="both arms were told to hold before this reply")
    hold_ms: float
    seq: int = Field(description="the log record of this pause (or of the first of its burst)")
    coalesced: int = Field(description="repeats of this caller's burst so far (not written)")
    message: str
    problems: list[str] = Field(default_factory=list,
                                description="what could not be read in the request (it held anyway)")


def _err(description: str) -> dict[str, Any]:
    return {"model": ErrorReply, "description": description}


_READ = {503: _err("the event log cannot be read (a damaged record)")}
_CONTROL = {
    401: _err("the operator token is missing or wrong (checked before the body)"),
    409: _err("the run cannot take this command now (nothing changed); `read_only` in a replay"),
    500: _err("the command failed inside the console; the robot holds"),
    503: _err("the console is stopping"),
}
_CSV = {"text/csv": {"schema": {"type": "string"}}}


def get_session(request: Request) -> Session:
    return request.app.state.session


SessionDep = Annotated[Session, Depends(get_session)]


def _token_ok(request: Request) -> bool:
    """``Authorization: Bearer <the operator token>`` (constant-time compare)."""
    scheme, _, token = request.headers.get("authorization", "").partition(" ")
    want: str = request.app.state.token
    return scheme.lower() == "bearer" and hmac.compare_digest(token.strip().encode(), want.encode())


def _read_only(request: Request) -> JSONResponse | None:
    """409 for any command to a console that has no robot (a replay), before anything else."""
    why = getattr(request.app.state, "read_only", "")
    if not why:
        return None
    return JSONResponse({"detail": {"error": "read_only", "message": why}}, status_code=409)


class _TokenFirst(APIRoute):
    """A control route that answers 401 before it reads the body: an unauthenticated caller
    learns nothing about what a valid body would be."""

    def get_route_handler(self) -> Callable[[Request], Any]:
        handler = super().get_route_handler()

        async def checked(request: Request) -> Response:
            if (refused := _read_only(request)) is not None:
                return refused
            if not _token_ok(request):
                return JSONResponse(
                    {"detail": {"error": "unauthorized", "message": "this call needs the operator token"}},
                    status_code=401, headers={"WWW-Authenticate": "Bearer"})
            return await handler(request)

        return checked


async def _do(coro) -> dict[str, Any]:
    try:
        return await coro
    except CommandRejected as exc:
        raise HTTPException(status_code=exc.status, detail=exc.detail()) from exc


router = APIRouter(prefix="/api")
control = APIRouter(prefix="/api", route_class=_TokenFirst)


@router.get("/status", summary="live state: phase, suture i of n, robot, last estimate, plan")
async def status(session: SessionDep) -> dict[str, Any]:
    return session.status()


def _caller(request: Request) -> str:
    """The server's own description of who sent a request (never what the caller claims),
    with the guard's check it failed, if any: ``api:10.0.0.5 (cross-origin)``."""
    host = request.client.host if request.client else "unknown"
    failed = request.scope.get("state", {}).get("guard_failed")
    return f"api:{host} ({failed})" if failed else f"api:{host}"


async def _read_capped(request: Request, limit: int) -> tuple[bytes, bool]:
    """At most ``limit`` bytes of the body; True if there was more (not read)."""
    buf = bytearray()
    async for chunk in request.stream():
        buf += chunk
        if len(buf) > limit:
            return bytes(buf[:limit]), True
    return bytes(buf), False


def _pause_source(raw: bytes, content_type: str, cut: bool) -> tuple[str | None, list[str]]:
    """The body's ``source`` if it is a valid PauseRequest, and what was wrong otherwise."""
    if cut:
        return None, [f"body longer than {MAX_PAUSE_BODY} bytes: ignored"]
    if not raw.strip():
        return None, []
    if content_type.split(";")[0].strip().lower() != "application/json":
        return None, [f"body of type {content_type[:60]!r} ignored (send application/json)"]
    try:
        return PauseRequest.model_validate_json(raw).source, []
    except ValidationError as exc:
        return None, [f"{'.'.join(map(str, e['loc'])) or 'body'}: {e['msg']}" for e in exc.errors()][:5]


@router.post(
    "/pause", summary="hold the robot now (no token needed; any body; logged)",
    response_model=PauseReply,
    responses={503: _err("the hold itself failed: use the hardware e-stop"),
               409: _err("a replay: there is no robot to hold (`read_only`)")},
    openapi_extra={
        "security": [],
        # Any body at all is accepted (and it holds): the schema promises nothing more.
        "requestBody": {"required": False, "description": (
            "optional: `{\"source\": <name, up to 64 of letters, digits, ' .:@-'>}` names the "
            "caller in the log; any other body or content type is reported in `problems`"),
            "content": {"application/json": {"schema": {}}}},
    },
)
async def pause(request: Request, session: SessionDep) -> Any:
    """Needs **no token**. Both arms hold before anything else is looked at; then the body
    (optional, ``{"source": ...}``) is read and whatever could not be used is reported in
    ``problems``: a pause is never refused, whatever its body, content type, Host or Origin
    (only a replay, which has no robot, answers 409 ``read_only``).
    Repeats from one caller while the robot holds are coalesced into one log record."""
    if (refused := _read_only(request)) is not None:  # a replay: there is no robot to hold
        return refused
    caller = _caller(request)
    try:
        hold_ms = session.pause_now(caller)
    except Exception as exc:  # noqa: BLE001 - say so plainly: the software hold failed
        return JSONResponse({"detail": {"error": "hold_failed", "message":
                             f"the robot could not be held ({exc}): use the hardware e-stop"}},
                            status_code=503)
    authenticated = _token_ok(request)
    try:
        raw, cut = await _read_capped(request, MAX_PAUSE_BODY)
    except Exception:  # noqa: BLE001 - the client went away mid-body: it held anyway
        raw, cut = b"", False
    claimed, problems = _pause_source(raw, request.headers.get("content-type", ""), cut)
    guard = request.scope.get("state", {}).get("guard_problem", "")
    if guard:
        problems.append(guard)
    # A foreign page is logged as what it is, even if it had the token and named itself.
    source = claimed if authenticated and claimed and not guard else caller
    extra: dict[str, Any] = {}
    if claimed and claimed != source:
        extra["claimed_source"] = claimed
    if problems:
        extra["problems"] = problems
    reply = await _do(session.pause(source, authenticated, caller=caller, hold_ms=hold_ms,
                                    extra=extra))
    return {**reply, "problems": problems}


@dataclass(frozen=True)
class CommandRoute:
    """One control call, ``POST /api/<command name>``: its body and the command it builds.

    The whole table is :data:`COMMAND_ROUTES`; a new command needs a line here, its class in
    ``core.control.machine`` (where ``allowed`` says when it is accepted) and a button."""

    command: type[SessionRequest]
    body: type[_Body]
    build: Callable[[Any], SessionRequest]
    summary: str
    description: str = ""
    body_required: bool = True


COMMAND_ROUTES: tuple[CommandRoute, ...] = (
    CommandRoute(SeenApproval, ApproveRequest,
                 lambda b: SeenApproval(m.Approve(b.suture_hash, b.operator, b.suture), b.run_id, b.status_seq),
                 "approve the displayed suture",
                 "Only in the approval state; names the run, the suture, that suture's own plan hash and "
                 "the status sequence number reviewed (409 if any is stale). The approval is committed "
                 "to the log before any motion it allows."),
    CommandRoute(m.Resume, OperatorRequest, lambda b: m.Resume(b.operator),
                 "resume after a pause", body_required=False),
    CommandRoute(m.TakeOver, OperatorRequest, lambda b: m.TakeOver(b.operator),
                 "hold; autonomy stops commanding", body_required=False),
    CommandRoute(m.HandBack, HandBackRequest,
                 lambda b: m.HandBack(b.operator, b.error_type, b.note, b.choice),
                 "record the error, hand back"),
    CommandRoute(m.Remeasure, OperatorRequest, lambda b: m.Remeasure(b.operator),
                 "review: estimate the needle again", body_required=False),
    CommandRoute(m.Accept, OperatorRequest, lambda b: m.Accept(b.operator),
                 "review: go ahead with the estimate shown", body_required=False),
    CommandRoute(m.Abort, OperatorRequest, lambda b: m.Abort(b.operator),
                 "end the trial; the robot holds", body_required=False),
    CommandRoute(SetSpeed, SpeedRequest, lambda b: SetSpeed(b.factor),
                 "simulation pacing (sim s per s)"),
)


def _command_endpoint(route: CommandRoute) -> Callable[..., Any]:
    """``POST /api/<name>``: validate the body, build the command, submit it to the session."""

    async def endpoint(session: Session, body: Any = None) -> CommandReply:
        if body is None:
            body = route.body()
        return await _do(session.submit(route.build(body)))

    body = inspect.Parameter(
        "body", inspect.Parameter.KEYWORD_ONLY,
        annotation=route.body if route.body_required else route.body | None,
        default=inspect.Parameter.empty if route.body_required else None,
    )
    session = inspect.Parameter("session", inspect.Parameter.KEYWORD_ONLY, annotation=SessionDep)
    endpoint.__signature__ = inspect.Signature([session, body])  # type: ignore[attr-defined]
    endpoint.__name__ = route.command.name
    return endpoint


for _route in COMMAND_ROUTES:
    control.add_api_route(
        f"/{_route.command.name}", _command_endpoint(_route), methods=["POST"],
        dependencies=[Security(_bearer)], summary=_route.summary, description=_route.description,
        response_model=CommandReply, responses=_CONTROL,
    )


@router.get("/events", summary="the event log (hash-chained records)",
            responses={**_READ, 200: {"content": _CSV, "description": "JSON, or CSV with format=csv"}})
async def events(
    session: SessionDep,
    after: Annotated[int, Query(ge=0, le=2**62)] = 0,
    limit: Annotated[int, Query(ge=1, le=10000)] = 500,
    run: Annotated[str | None, Query(max_length=64, pattern=r"^[\w.-]+$")] = None,
    all_runs: bool = False,
    format: Literal["json", "csv"] = "json",
) -> Any:
    run_id = None if all_runs else (run or session.run_id)
    recs = await asyncio.to_thread(session.store.records, run_id, after, limit)
    if format == "json":
        return {"run_id": run_id, "events": [r.to_dict() for r in recs]}
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["seq", "run_id", "t_wall", "t_s", "kind", "data", "prev_hash", "hash"])
    for r in recs:
        w.writerow([r.seq, r.run_id, r.t_wall, r.t_s, r.kind,
                    json.dumps(r.data, sort_keys=True), r.prev_hash, r.hash])
    return Response(buf.getvalue(), media_type="text/csv",
                    headers={"Content-Disposition": 'attachment; filename="stitch-events.csv"'})


@router.get("/log/verify", summary="check the log: keyed hash chain and signed head checkpoints",
            responses=_READ)
async def log_verify(session: SessionDep) -> dict[str, Any]:
    v = await asyncio.to_thread(session.store.verify)
    return {"ok": v.ok, "records": v.records, "head_hash": v.head_hash,
            "first_bad_seq": v.first_bad_seq, "reason": v.reason, "checkpoints": v.checkpoints}


@router.get("/metrics", summary="Table I metrics: this run and all runs in the log",
            responses={**_READ, 200: {"content": {"application/json": {"schema": {"type": "object"}}, **_CSV},
                                      "description": "JSON, or CSV with format=csv"}})
async def metrics(
    session: SessionDep, format: Literal["json", "csv"] = "json"
) -> Response:
    m = await asyncio.to_thread(session.metrics)
    if format == "json":
        return JSONResponse(
            m, headers={"Content-Disposition": 'inline; filename="stitch-metrics.json"'}
        )
    buf = io.StringIO()
    rows = [{"scope": "this_run", **_flat(m["this_run"])}, {"scope": "all_runs", **_flat(m["all_runs"])}]
    keys = list(dict.fromkeys(k for r in rows for k in r))
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    w.writerows(rows)
    return Response(
        buf.getvalue(), media_type="text/csv",
        headers={"Content-Disposition": 'attachment; filename="stitch-metrics.csv"'},
    )


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}_"))
        elif not isinstance(v, list):
            out[f"{prefix}{k}"] = v
    return out


async def _not_found(request: Request, exc: StarletteHTTPException) -> Response:
    """A POST to an unknown /api/ path names the known commands; a wrong method stays 405."""
    if exc.status_code == 404 and request.method == "POST" and request.url.path.startswith("/api/"):
        known = [*(r.command.name for r in COMMAND_ROUTES), "pause"]
        name = request.url.path.removeprefix("/api/")[:64]
        return JSONResponse(status_code=404, content={"detail": {
            "error": "unknown_command", "message": f"unknown command {name!r}; known: {', '.join(known)}"}})
    if isinstance(exc.detail, str):  # Starlette's own (400 unreadable body, 405): our shape
        code = {400: "bad_request", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        return JSONResponse(status_code=exc.status_code, headers=getattr(exc, "headers", None),
                            content={"detail": {"error": code, "message": exc.detail}})
    return await http_exception_handler(request, exc)


async def _store_error(_request: Request, exc: StoreError) -> JSONResponse:
    return JSONResponse(status_code=503, content={"detail": {"error": "log_damaged", "message": str(exc)}})


@router.websocket("/ws")
async def live(ws: WebSocket) -> None:
    """Live state. Send ``{"type": "auth", "token": ...}`` to count as a connected operator,
    then ``{"type": "heartbeat"}`` at least every 0.5 s; the server pushes
    ``{"type": "status", ...}`` at 10 Hz and ``{"type": "event", ...}`` as records commit."""
    session: Session = ws.app.state.session
    await ws.accept()
    presence = session.presence.open_client("websocket")
    queue = session.subscribe()

    async def pump() -> None:
        while True:
            msg = await queue.get()
            await ws.send_text(json.dumps(msg, allow_nan=False))

    sender = asyncio.create_task(pump())
    try:
        await ws.send_text(json.dumps({"type": "status", "status": session.status()}))
        while True:
            try:
                msg = json.loads(await ws.receive_text())
            except (json.JSONDecodeError, KeyError):  # not JSON text (KeyError: a binary frame)
                await ws.send_text(json.dumps({"type": "error", "message": "not JSON"}))
                continue
            kind = msg.get("type") if isinstance(msg, dict) else None
            if kind == "auth":
                tok = str(msg.get("token", ""))
                ok = hmac.compare_digest(tok.encode(), ws.app.state.token.encode())
                if ok:
                    presence.authenticate()
                await ws.send_text(json.dumps({"type": "auth", "ok": ok}))
            elif kind == "heartbeat":
                presence.beat()
            else:
                await ws.send_text(json.dumps(
                    {"type": "error", "message": f"unknown message type {kind!r}; "
                     "known: auth, heartbeat (control goes through the REST calls)"}))
    except WebSocketDisconnect:
        pass
    finally:
        sender.cancel()
        session.unsubscribe(queue)
        presence.close()


async def _invalid(_request: Request, exc: RequestValidationError) -> JSONResponse:
    """422 that never echoes a non-finite input back (it would not be valid JSON)."""
    errors = [
        {"loc": list(e.get("loc", ())), "msg": e.get("msg", ""), "type": e.get("type", "")}
        for e in exc.errors()
    ]
    return JSONResponse(status_code=422, content={"detail": errors})


def api_docs_html(spec: dict[str, Any]) -> str:
    """The OpenAPI document as one self-contained page (Swagger UI would need a CDN)."""
    from html import escape

    def schema_rows(body: dict[str, Any]) -> str:
        ref = body.get("$ref") or next((a.get("$ref") for a in body.get("anyOf", []) if "$ref" in a), None)
        sch = body if "properties" in body else \
            spec.get("components", {}).get("schemas", {}).get((ref or "").rsplit("/", 1)[-1], {})
        if not sch:
            return ""
        rows = []
        for name, f in sch.get("properties", {}).items():
            lim = ", ".join(f"{k} {f[k]}" for k in ("minimum", "maximum", "exclusiveMinimum",
                            "exclusiveMaximum", "minLength", "maxLength", "pattern", "enum") if k in f)
            rows.append(f"<tr><td><code>{escape(name)}</code></td><td>{escape(str(f.get('type', '')))}"
                        f"</td><td>{escape(lim)}</td><td>{escape(f.get('description', ''))}</td></tr>")
        return "<table><tr><th>field</th><th>type</th><th>limits</th><th></th></tr>" + "".join(rows) + "</table>"

    parts = [f"<h1>{escape(spec['info']['title'])} API</h1><p>{escape(spec['info'].get('description', ''))}</p>",
             "<p>Machine-readable: <a href='/openapi.json'>/openapi.json</a>. Live state: WebSocket "
             "<code>/api/ws</code> (send <code>{\"type\":\"auth\",\"token\":...}</code>, then heartbeats).</p>"]
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            body = op.get("requestBody", {}).get("content", {}).get("application/json", {}).get("schema", {})
            auth = ("needs the operator token" if op.get("security")
                    else "no token needed (logged with who sent it)" if method == "post" else "")
            params = ", ".join(f"{p['name']}" for p in op.get("parameters", []))
            parts.append(
                f"<h3><code>{method.upper()} {escape(path)}</code> {escape(op.get('summary', ''))}</h3>"
                f"<p>{escape(op.get('description', '') or '')}</p>"
                + (f"<p>query: <code>{escape(params)}</code></p>" if params else "")
                + (f"<p><b>{auth}</b></p>" if auth else "") + schema_rows(body))
    style = ("body{font-family:sans-serif;max-width:60rem;margin:1rem auto;padding:0 1rem}"
             "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:2px 6px;font-size:.85rem}")
    return f"<!doctype html><meta charset=utf-8><title>stitch API</title><style>{style}</style>" + "".join(parts)


_ERROR_JSON = {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorReply"}}}
_GUARD_400 = "the Host header is not this console's (DNS rebinding guard; `bad_host`)"
_GUARD_403 = "a browser request from another origin (`cross_origin`)"
_WRONG_METHOD = "this path does not take that method (`method_not_allowed`)"


def _document_guard(app: FastAPI) -> None:
    """Document what answers before any route: :mod:`console.guard` (400 for a foreign Host,
    403 for a foreign Origin on a state-changing request; never for pause, which always
    holds) and the router (405 for a method the path lacks). They hold for every route of
    the app, those of other modules too, so they are added here, to every operation."""
    generate = app.openapi

    def openapi() -> dict[str, Any]:
        spec = generate()  # cached by FastAPI: the additions below are made once, in place
        for path, ops in spec.get("paths", {}).items():
            for method, op in ops.items():
                responses = op.setdefault("responses", {})
                if not (method == "post" and path == PAUSE_PATH):
                    responses.setdefault("400", {"description": _GUARD_400, "content": _ERROR_JSON})
                    if method.upper() not in SAFE_METHODS:
                        responses.setdefault("403", {"description": _GUARD_403, "content": _ERROR_JSON})
                responses.setdefault("405", {"description": _WRONG_METHOD, "content": _ERROR_JSON})
                op["responses"] = dict(sorted(responses.items()))
        return spec

    app.openapi = openapi  # type: ignore[method-assign]


def install(app: FastAPI) -> None:
    app.include_router(router)
    app.include_router(control)
    _document_guard(app)

    @app.get("/docs", include_in_schema=False)
    async def docs() -> Response:
        return Response(api_docs_html(app.openapi()), media_type="text/html")

    app.add_exception_handler(RequestValidationError, _invalid)
    app.add_exception_handler(StarletteHTTPException, _not_found)
    app.add_exception_handler(StoreError, _store_error)
