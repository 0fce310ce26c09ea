"""Websockets: the robot feed (``/api/v1/robots/{robot_id}/stream``, see :mod:`app.protocol`) and the
dashboard's live events (``/api/v1/events``, JSON)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import re
import time
from collections.abc import Callable
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from fastapi.concurrency import run_in_threadpool

from app.api.common import api_key_of
from app.auth import Principal
from app.leases import NotOwner
from app.protocol import (
    CLOSE_FORBIDDEN,
    CLOSE_REDIRECT,
    CLOSE_UNAUTHORIZED,
    CLOSE_UNSUPPORTED,
    ROBOT_MESSAGES,
    Ack,
    Close,
    ErrorMsg,
    Hello,
    ProtocolError,
    Reply,
    TfMsg,
    pack,
    seq_of,
    unpack,
)
from app.robot_stream import RobotStream
from app.service import MapGone, Service
from engine.errors import SemmapError

log = logging.getLogger("semmap.stream")
router = APIRouter()
ROBOT_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$")


def _auth(ws: WebSocket) -> Principal | None:
    svc: Service = ws.app.state.service
    p: Principal | None = svc.keys.principal(api_key_of(ws.headers, ws.query_params))
    return p


@router.websocket("/api/v1/robots/{robot_id}/stream")
async def robot_stream(ws: WebSocket, robot_id: str) -> None:
    svc: Service = ws.app.state.service
    p = _auth(ws)
    refusal = None
    if p is None:
        refusal = (CLOSE_UNAUTHORIZED, "missing, unknown or revoked API key")
    elif not ROBOT_ID.match(robot_id):
        refusal = (CLOSE_FORBIDDEN, "robot id must be 1-64 letters, digits, '_', '-', '.'")
    elif not (p.role == "admin" or (p.role == "robot" and p.robot_id == robot_id)):
        refusal = (CLOSE_FORBIDDEN, f"this key may not stream as robot {robot_id!r}")
    await ws.accept()  # accepted first, so the robot gets the close code and reason, not a bare HTTP 403
    if refusal is not None:
        await ws.close(*refusal)
        return
    assert p is not None
    loop = asyncio.get_running_loop()
    outbox: asyncio.Queue[Reply | Close | None] = asyncio.Queue()

    def send(msg: Reply | Close) -> None:  # thread-safe
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(outbox.put_nowait, msg)

    async def sender() -> None:
        while True:
            msg = await outbox.get()
            if msg is None:
                return
            if isinstance(msg, Close):
                with contextlib.suppress(Exception):
                    await ws.close(msg.code, msg.reason)
                return
            if isinstance(msg, ErrorMsg):
                svc.metrics.errors.labels(msg.code).inc()
            try:
                await ws.send_bytes(pack(msg))
            except Exception:
                return

    def refuse(stream: RobotStream | None, error: ErrorMsg) -> None:
        """The error reply; a frame refused on receipt is then also acked as rejected (it is done)."""
        send(error)
        seq = error.seq
        if stream is not None and seq is not None and stream.duplicate(seq) is None:
            stream.refused(seq)
            send(Ack.rejected(seq, error.code))

    send_task = asyncio.create_task(sender())
    stream: RobotStream | None = None
    close_code, close_reason = 1000, ""
    try:
        while True:
            message = await ws.receive()
            if message["type"] == "websocket.disconnect":
                break
            t_recv = time.perf_counter()
            data = message.get("bytes")
            if data is None:
                close_code, close_reason = CLOSE_UNSUPPORTED, "text messages are not part of the protocol: send msgpack"
                break
            seq_hint: int | None = None
            try:
                msg = unpack(data)
                seq_hint = seq_of(msg)
                kind = msg["type"]
                if kind == "hello":
                    if stream is not None:
                        raise ProtocolError("hello_again", "hello was already accepted on this connection")
                    try:
                        stream = await _hello(svc, ws, p, robot_id, msg, send)
                    except NotOwner as exc:
                        send(ErrorMsg("not_owner", f"{exc}: say hello there (close code {CLOSE_REDIRECT})"))
                        close_code, close_reason = CLOSE_REDIRECT, exc.url
                        break
                elif stream is None:
                    # The error echoes the message's seq field as sent, whatever it holds.
                    raise ProtocolError("hello_required", f"send 'hello' before {kind!r}", msg.get("seq"))
                elif kind == "frame":
                    ack = stream.receive(msg, t_recv)
                    if ack is not None:
                        send(ack)
                elif kind == "tf":
                    stream.add_tf(TfMsg.from_json(msg).edges)
                elif kind == "bye":
                    detaching, stream = stream, None
                    await run_in_threadpool(svc.detach_stream, detaching, True)
                    close_reason = "session ended"
                    break
                else:
                    expected = ", ".join(ROBOT_MESSAGES)
                    raise ProtocolError("unknown_type", f"message type {kind!r} unknown; expected {expected}")
            except ProtocolError as exc:
                refuse(stream, ErrorMsg.of(exc))
            except SemmapError as exc:  # any other input problem: the message is refused, the stream goes on
                refuse(stream, ErrorMsg("bad_input", str(exc), seq_hint))
            except Exception as exc:
                log.exception("robot %s: unexpected error on a %d-byte message", robot_id, len(data))
                refuse(stream, ErrorMsg("internal_error", f"the server failed on this message: {exc!r}", seq_hint))
    except WebSocketDisconnect:
        pass
    finally:
        if stream is not None:
            await run_in_threadpool(svc.detach_stream, stream)
        await outbox.put(None)
        with contextlib.suppress(Exception):
            await asyncio.wait_for(send_task, 5.0)
        with contextlib.suppress(Exception):
            await ws.close(close_code, close_reason)


async def _hello(
    svc: Service, ws: WebSocket, p: Principal, robot_id: str, msg: dict[str, Any], send: Callable[[Reply | Close], None]
) -> RobotStream:
    hello = Hello.from_json(msg, svc.limits)
    row = await run_in_threadpool(svc.map_by_name, hello.map_name)
    if row is None:
        raise ProtocolError(
            "unknown_map",
            f"no map named {hello.map_name!r}: create it first (POST /api/v1/maps or /api/v1/maps/import)",
        )
    if p.map_id is not None and p.map_id != row.id:
        raise ProtocolError("forbidden_map", f"this key may stream to map {p.map_id} only, not {row.id}")
    try:
        stream, welcome = await run_in_threadpool(svc.attach_stream, robot_id, row.id, hello, send)
    except MapGone:
        raise ProtocolError(
            "unknown_map", f"map {hello.map_name!r} was deleted while this robot said hello; no session was opened"
        ) from None
    send(welcome)
    how = "resumed" if welcome.resumed else "new"
    log.info("robot %s: %s session %d on map %r", robot_id, how, welcome.session_id, hello.map_name)
    return stream


@router.websocket("/api/v1/events")
async def events(ws: WebSocket) -> None:
    """Live map events for dashboards (JSON text): landmark changes and robot status."""
    svc: Service = ws.app.state.service
    p = _auth(ws)
    await ws.accept()
    if p is None:
        await ws.close(CLOSE_UNAUTHORIZED, "this stream needs an operator or admin key (?api_key=...)")
        return
    if not p.can("read"):
        await ws.close(CLOSE_FORBIDDEN, f"a {p.role!r} key may not read events (needs operator or admin)")
        return
    q = svc.bus.subscribe()
    scope = p.map_id if p.role != "admin" else None

    async def forward() -> None:
        robots = [rid for rid, s in list(svc.streams.items()) if scope is None or s.map_id == scope]
        await ws.send_json({"type": "hello", "robots": robots})
        while True:
            msg = await q.get()
            if scope is not None and msg.get("map_id") != scope:
                continue  # a key limited to one map sees that map's events only
            await ws.send_json(msg)

    async def until_closed() -> None:
        # Reading is what notices a closed browser tab or a server shutting down.
        while (await ws.receive())["type"] != "websocket.disconnect":
            pass

    tasks = [asyncio.create_task(forward()), asyncio.create_task(until_closed())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(BaseException):
                await t
        svc.bus.unsubscribe(q)
