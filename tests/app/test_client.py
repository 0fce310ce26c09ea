"""The robot client against a server that dies mid-handshake: a clear ClientError, and reconnect retries."""

from __future__ import annotations

import asyncio
import socket
import threading
import time

import pytest

from app.client import ClientError, RobotClient, reconnect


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
