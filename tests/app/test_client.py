"""The robot client against a server that dies mid-handshake: a clear ClientError, and reconnect retries."""

from __future__ import annotations

import asyncio
import socket
import threading
import time

import pytest

from app.client import ClientError, ClientStats, RobotClient, reconnect


def _dropping_server() -> tuple[socket.socket, threading.Event]:
    """A listener on 127.0.0.1 that accepts each connection and closes it before answering (as a server
    killed with connections in its backlog does)."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(8)
    srv.settimeout(0.2)
    stop = threading.Event()

    def run() -> None:
        while not stop.is_set():
            try:
                conn, _ = srv.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            conn.recv(4096)  # the client's HTTP upgrade request
            conn.close()

    threading.Thread(target=run, daemon=True).start()
    return srv, stop


def test_a_connection_dropped_mid_handshake_is_a_client_error_that_reconnect_retries() -> None:
    srv, stop = _dropping_server()
    url = f"ws://127.0.0.1:{srv.getsockname()[1]}"
    try:
        client = RobotClient(url, "r1", {"type": "hello"})
        with pytest.raises(ClientError, match="handshake failed"):
            asyncio.run(client.connect())
        t0 = time.monotonic()
        with pytest.raises(ClientError, match="could not reconnect within 1 s"):
            asyncio.run(reconnect(client, 1.0, ConnectionError("lost")))
        assert 0.5 < time.monotonic() - t0 < 10  # it kept trying with backoff, then gave up
    finally:
        stop.set()
        srv.close()


def test_a_frame_the_server_refused_is_never_resent() -> None:
    """An error reply for a frame's seq means that frame is done: when the connection is then lost
    (here the server closes it before the frame's ack), the client reconnects and goes on after it.
    The real server acks a refused frame as well; this one stops short of that, as a connection lost
    between the two replies would."""
    from websockets.asyncio.server import ServerConnection, serve

    from app.client import stream_frames
    from app.protocol import error_message, pack, unpack

    received: list[int] = []
    mapped = [-1]

    async def handler(ws: ServerConnection) -> None:
        async for raw in ws:
            msg = unpack(raw if isinstance(raw, bytes) else raw.encode())
            if msg["type"] == "hello":
                welcome = {"type": "welcome", "v": 1, "session_id": 1, "map_id": 1, "last_seq": mapped[0]}
                await ws.send(pack({**welcome, "resumed": "session_id" in msg, "queue_frames": 8}))
            elif msg["type"] == "frame":
                received.append(msg["seq"])
                if msg["seq"] == 2:
                    await ws.send(pack(error_message("bad_tf", "tf: frame 'x' already has parent 'y'", 2)))
                    await ws.close(1011, "gone")
                    return
                mapped[0] = msg["seq"]
                await ws.send(pack({"type": "ack", "v": 1, "seq": msg["seq"], "status": "accepted"}))

    async def go() -> ClientStats:
        async with serve(handler, "127.0.0.1", 0) as server:
            port = next(iter(server.sockets)).getsockname()[1]
            client = RobotClient(f"ws://127.0.0.1:{port}", "r1", {"type": "hello", "v": 1})
            await client.connect()
            frames = [{"type": "frame", "v": 1, "seq": i} for i in range(6)]
            stats = await asyncio.wait_for(stream_frames(client, frames, window=1, reconnect_s=10), 60)
            await client.close()
            return stats

    stats = asyncio.run(go())
    assert received.count(2) == 1, f"the refused frame was sent {received.count(2)} times: {received}"
    assert sorted(set(received)) == list(range(6))
    assert stats.rejected == 1 and stats.accepted == 5 and stats.reconnects == 1
    assert [e.seq for e in stats.errors] == [2]
