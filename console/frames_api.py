"""The live camera over HTTP: the newest frame at a stable URL, and a push when it changes.

``GET /api/frames/left.jpg`` serves the newest pair's left image (``?eye=right`` the right
one) as JPEG, with the overlays on ``?overlay=1`` (all layers) or the ones named in
``?layers=plan,centre,needle,tools``; ``?zoom=1`` crops it to the work site around the plan.
``ETag`` and ``X-Frame-Seq`` name the picture, so a
browser asks with ``If-None-Match`` and gets 304 when nothing changed. The WebSocket
``/api/frames/ws`` sends ``{"type": "frame", "seq": n}`` as soon as a new frame exists, so
the dashboard fetches it without a polling delay. Reads are open, as ``/api/status`` is.
"""

from __future__ import annotations

import asyncio
import json
from typing import Annotated, Literal

from fastapi import APIRouter, HTTPException, Query, Request, WebSocket
from fastapi.responses import Response
from starlette.websockets import WebSocketDisconnect

from console.api import ErrorReply
from console.live_camera import LAYERS, LiveCamera

router = APIRouter(prefix="/api/frames", tags=["camera"])


def _camera(app_state: object) -> LiveCamera:
    cam = getattr(app_state, "live_camera", None)
    if cam is None:
        raise HTTPException(status_code=404, detail={"error": "no_camera",
                                                     "message": "this run has no camera"})
    return cam


def _layers(overlay: bool, layers: str | None) -> frozenset[str]:
    if layers is None:
        return frozenset(LAYERS) if overlay else frozenset()
    names = frozenset(x for x in layers.split(",") if x)
    unknown = names - set(LAYERS)
    if unknown:
        raise HTTPException(status_code=422, detail={
            "error": "unknown_layer",
            "message": f"unknown overlay layer(s) {', '.join(sorted(unknown))}; known: {', '.join(LAYERS)}"})
    return names


_JPEG = {"image/jpeg": {"schema": {"type": "string", "format": "binary"}}}
_VALIDATION = {"type": "object", "required": ["detail"],  # FastAPI's list of field errors
               "properties": {"detail": {"type": "array", "items": {"type": "object"}}}}


@router.get("/left.jpg", summary="the newest camera frame (JPEG), overlays on request",
            response_class=Response,  # the 200 is JPEG only (FastAPI would also list JSON)
            responses={200: {"content": _JPEG, "description": "the frame (ETag, X-Frame-Seq)"},
                       304: {"description": "unchanged since the If-None-Match ETag"},
                       404: {"model": ErrorReply, "description": "this run has no camera (`no_camera`)"},
                       422: {"description": "a bad query, or an unknown overlay layer (`unknown_layer`)",
                             "content": {"application/json": {"schema": {"anyOf": [
                                 _VALIDATION, {"$ref": "#/components/schemas/ErrorReply"}]}}}},
                       503: {"model": ErrorReply, "description": "no camera frame yet (`no_frame`, Retry-After)"}})
async def left_jpg(
    request: Request,
    overlay: bool = False,
    eye: Literal["left", "right"] = "left",
    layers: Annotated[str | None, Query(max_length=64, pattern=r"^[a-z,]*$")] = None,
    zoom: bool = False,
) -> Response:
    cam = _camera(request.app.state)
    chosen = _layers(overlay, layers)
    enc = await asyncio.to_thread(cam.encode, eye, chosen, 80, zoom)
    if enc is None:
        raise HTTPException(status_code=503, detail={"error": "no_frame", "message": "no camera frame yet"},
                            headers={"Retry-After": "1"})
    headers = {"ETag": enc.etag, "X-Frame-Seq": str(enc.seq), "Cache-Control": "no-cache"}
    if request.headers.get("if-none-match") == enc.etag:
        return Response(status_code=304, headers=headers)
    return Response(enc.jpeg, media_type="image/jpeg", headers=headers)


@router.websocket("/ws")
async def frames_ws(ws: WebSocket) -> None:
    """Pushes ``{"type": "frame", "seq": n}`` for every new frame (and every 2 s as a beat)."""
    cam = getattr(ws.app.state, "live_camera", None)
    await ws.accept()
    if cam is None:
        await ws.send_text(json.dumps({"type": "no_camera"}))
        await ws.close()
        return

    async def drain() -> None:  # the client has nothing to say; notice when it leaves
        while True:
            await ws.receive_text()

    reader = asyncio.create_task(drain())
    seq = -2
    try:
        while not reader.done():
            seq = await cam.wait_newer(seq, timeout_s=2.0)
            await ws.send_text(json.dumps({"type": "frame", "seq": seq}))
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        reader.cancel()
