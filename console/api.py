"""REST + WebSocket API of the console (documented at ``/docs``).

Reads (status, events, metrics) are open to anyone who can reach the port; every control
call needs ``Authorization: Bearer <operator token>`` except **pause**, which anyone may send
(IEC 62443-3-3: logins must not hinder emergency actions); it is logged with whether the
caller showed the token. Every request body is a pydantic model that forbids unknown keys
and non-finite numbers, so bad input is a 422 that changes nothing. Commands the run cannot
take in its current phase are a 409 with the reason; unknown commands a 404 naming the known
ones. The bearer token is never sent automatically by a browser, so these routes are not
open to cross-site request forgery.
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

from fastapi.exceptions import RequestValidationError
from fastapi import APIRouter, Depends, FastAPI, HTTPException, Query, Request, WebSocket
from fastapi.responses import JSONResponse, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, ConfigDict, Field
from starlette.websockets import WebSocketDisconnect

from console.session import CommandRejected, Request as SessionRequest, SeenApproval, Session, SetSpeed
from core.control import machine as m

_bearer = HTTPBearer(auto_error=False, description="the operator token printed by `stitch demo`")


class _Body(BaseModel):
    """Strict request body: unknown keys and NaN/Infinity are rejected (422)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, str_strip_whitespace=True)


Operator = Annotated[
    str, Field(min_length=1, max_length=64, pattern=r"^[\w .@-]+$", description="who acts")
]


class ApproveRequest(_Body):
    run_id: str = Field(max_length=64, pattern=r"^[\w.-]+$", description="the run shown (status run_id)")
    suture: int = Field(ge=1, le=1000, description="the suture shown, 1-based (status suture)")
    suture_hash: str = Field(
        pattern=r"^[0-9a-f]{8,128}$", description="that suture's own plan hash (status plan.suture_hash)"
    )
    status_seq: int = Field(ge=0, le=2**62, description="last_seq of the status the surgeon reviewed")
    operator: Operator = "operator"


class PauseRequest(_Body):
    source: str = Field("api", min_length=1, max_length=64, pattern=r"^[\w .:@-]+$")


class OperatorRequest(_Body):
    operator: Operator = "operator"


class HandBackRequest(_Body):
    operator: Operator = "operator"
    error_type: Literal["A", "T", "I", "M"] = Field(
        description="(A)lignment, (T)hread, (I)nsertion or (M)issed grasp"
    )
    note: str = Field("", max_length=500)
    choice: Literal["retry", "done", "skip", "end"] = Field(
        description="retry the current step, it was done by hand (go on with the next step), "
        "skip this suture (not placed), or end the trial"
    )


class SpeedRequest(_Body):
    factor: float = Field(ge=0.1, le=20.0, description="simulated seconds per wall second")


def get_session(request: Request) -> Session:
    return request.app.state.session


SessionDep = Annotated[Session, Depends(get_session)]


def _token_ok(request: Request, creds: HTTPAuthorizationCredentials | None) -> bool:
    want: str = request.app.state.token
    return creds is not None and hmac.compare_digest(creds.credentials.encode(), want.encode())


def require_operator(
    request: Request,
    creds: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> None:
    """Control calls: the operator token, or 401."""
    if not _token_ok(request, creds):
        raise HTTPException(
            status_code=401,
            detail={"error": "unauthorized", "message": "this call needs the operator token"},
            headers={"WWW-Authenticate": "Bearer"},
        )


OperatorAuth = Depends(require_operator)


async def _do(coro) -> dict[str, Any]:
    try:
        return await coro
    except CommandRejected as exc:
        raise HTTPException(status_code=exc.status, detail=exc.detail()) from exc


router = APIRouter(prefix="/api")


@router.get("/status", summary="live state: phase, suture i of n, robot, last estimate, plan")
async def status(session: SessionDep) -> dict[str, Any]:
    return session.status()


@router.post("/pause", summary="hold the robot now (no token needed; logged)")
async def pause(
    request: Request,
    session: SessionDep,
    creds: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
    body: PauseRequest | None = None,
) -> dict[str, Any]:
    source = body.source if body is not None else "api"
    return await _do(session.pause(source, authenticated=_token_ok(request, creds)))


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
    CommandRoute(m.Abort, OperatorRequest, lambda b: m.Abort(b.operator),
                 "end the trial; the robot holds", body_required=False),
    CommandRoute(SetSpeed, SpeedRequest, lambda b: SetSpeed(b.factor),
                 "simulation pacing (sim s per s)"),
)


def _command_endpoint(route: CommandRoute) -> Callable[..., Any]:
    """``POST /api/<name>``: validate the body, build the command, submit it to the session."""

    async def endpoint(session: Session, body: Any = None) -> dict[str, Any]:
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
    router.add_api_route(
        f"/{_route.command.name}", _command_endpoint(_route), methods=["POST"],
        dependencies=[OperatorAuth], summary=_route.summary, description=_route.description,
    )


@router.get("/events", summary="the event log (hash-chained records)")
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


@router.get("/log/verify", summary="recompute the log's hash chain")
async def log_verify(session: SessionDep) -> dict[str, Any]:
    v = await asyncio.to_thread(session.store.verify)
    return {"ok": v.ok, "records": v.records, "head_hash": v.head_hash,
            "first_bad_seq": v.first_bad_seq, "reason": v.reason, "checkpoints": v.checkpoints}


@router.get("/metrics", summary="Table I metrics: this run and all runs in the log")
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


@router.post("/{name}", include_in_schema=False)
async def unknown_command(name: str) -> None:
    known = [*(r.command.name for r in COMMAND_ROUTES), "pause"]
    raise HTTPException(
        status_code=404,
        detail={"error": "unknown_command",
                "message": f"unknown command {name!r}; known: {', '.join(known)}"},
    )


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
            except json.JSONDecodeError:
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

    def schema_rows(ref: str | None) -> str:
        if not ref:
            return ""
        sch = spec.get("components", {}).get("schemas", {}).get(ref.rsplit("/", 1)[-1], {})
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
            ref = body.get("$ref") or next((a.get("$ref") for a in body.get("anyOf", []) if "$ref" in a), None)
            auth = ("no token needed (logged with who sent it)" if path.endswith("/pause")
                    else "needs the operator token" if op.get("security") else "")
            params = ", ".join(f"{p['name']}" for p in op.get("parameters", []))
            parts.append(
                f"<h3><code>{method.upper()} {escape(path)}</code> {escape(op.get('summary', ''))}</h3>"
                f"<p>{escape(op.get('description', '') or '')}</p>"
                + (f"<p>query: <code>{escape(params)}</code></p>" if params else "")
                + (f"<p><b>{auth}</b></p>" if auth else "") + schema_rows(ref))
    style = ("body{font-family:sans-serif;max-width:60rem;margin:1rem auto;padding:0 1rem}"
             "table{border-collapse:collapse}td,th{border:1px solid #ccc;padding:2px 6px;font-size:.85rem}")
    return f"<!doctype html><meta charset=utf-8><title>stitch API</title><style>{style}</style>" + "".join(parts)


def install(app: FastAPI) -> None:
    app.include_router(router)

    @app.get("/docs", include_in_schema=False)
    async def docs() -> Response:
        return Response(api_docs_html(app.openapi()), media_type="text/html")

    app.add_exception_handler(RequestValidationError, _invalid)
