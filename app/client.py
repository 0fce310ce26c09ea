"""The robot-side client: connect, say hello, stream frames at a target rate, collect acks, reconnect.

Importable without a server and without FastAPI::

    from app.client import RobotClient, stream_frames
    async with RobotClient(url, "r1", hello) as client:
        await stream_frames(client, frames, rate_hz=15)

``hello`` is a :class:`app.protocol.Hello` (or its map); ``frames`` yields ``frame`` messages
(:class:`app.protocol.FrameMsg`, or their maps) with increasing ``seq``. The replies are read into the
protocol's own types (:class:`~app.protocol.Welcome`, :class:`~app.protocol.Ack`,
:class:`~app.protocol.ErrorMsg`).
On a lost connection the client reconnects (with backoff), says hello again and continues after the
server's ``last_seq``: a recorded sequence (``resend=True``) picks up with the first frame the server
has not handled, a live robot just goes on with its newest frame. A frame the server answered with
an error (or acked as rejected or dropped) is done and never resent.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
import urllib.error
import urllib.request
import uuid
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import websockets
from websockets.asyncio.client import ClientConnection
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus, InvalidURI

from app.protocol import (
    CLOSE_REDIRECT,
    Ack,
    AckEvent,
    AckStatus,
    Bye,
    ErrorMsg,
    FrameMsg,
    Hello,
    ProtocolError,
    Welcome,
    pack,
    read_reply,
    unpack,
)

log = logging.getLogger("semmap.client")


class ClientError(RuntimeError):
    """The server refused us (bad key, bad hello) or cannot be reached. ``status``: the HTTP status of a
    refused REST call (None otherwise)."""

    def __init__(self, message: str, status: int | None = None) -> None:
        super().__init__(message)
        self.status = status


_SCHEMES = {"ws": "ws", "wss": "wss", "http": "ws", "https": "wss"}


def ws_url(url: str) -> str:
    """The server's websocket address: ``ws://`` / ``wss://`` as given, ``http://`` / ``https://`` turned into
    them. Any other form is a ClientError that says what is expected."""
    scheme, sep, rest = url.strip().partition("://")
    if not sep or scheme.lower() not in _SCHEMES or not rest.strip("/"):
        raise ClientError(
            f"{url!r} is not a server address: give ws://HOST:PORT or http://HOST:PORT (or wss://, https://)"
        )
    return f"{_SCHEMES[scheme.lower()]}://{rest}"


@dataclass
class ClientStats:
    """What the server answered, counted per frame outcome."""

    sent: int = 0
    accepted: int = 0
    dropped: int = 0
    rejected: int = 0
    duplicate: int = 0
    reconnects: int = 0
    redirects: int = 0
    """hellos a replica answered with the map's owner (close 4307), followed"""
    events: list[AckEvent] = field(default_factory=list)
    """the landmark changes of the accepted frames' acks"""
    errors: list[ErrorMsg] = field(default_factory=list)
    latency_ms: list[float] = field(default_factory=list)
    rtt_ms: list[float] = field(default_factory=list)


Outgoing = FrameMsg | Mapping[str, Any]
"""A message to send: a frame, or any message's map."""


class _Redirect(Exception):
    def __init__(self, url: str) -> None:
        super().__init__(url)
        self.url = url


MAX_REDIRECTS = 4
"""Redirects (close 4307) one connect follows before giving up: a map's owner changing hands meanwhile."""


class RobotClient:
    """A robot's connection. ``url`` is a server's address, or several replicas' (tried in turn when one cannot
    be reached); a replica that does not own the robot's map sends the client to the one that does."""

    def __init__(
        self,
        url: str | Sequence[str],
        robot_id: str,
        hello: Hello | Mapping[str, Any],
        api_key: str | None = None,
        max_message_bytes: int = 64 * 1024 * 1024,
        on_ack: Callable[[Ack], None] | None = None,
    ) -> None:
        self.robot_id = robot_id
        self.urls = [self._stream_url(u) for u in ([url] if isinstance(url, str) else url)]
        if not self.urls:
            raise ClientError("no server address given")
        self._home = 0
        self.url = self.urls[0]
        """The address connected to (or tried next): one of ``urls``, or the owner a replica redirected to."""
        self.hello = hello
        self.api_key = api_key
        self.max_message_bytes = max_message_bytes
        self.on_ack = on_ack
        self.ws: ClientConnection | None = None
        self.session: Welcome | None = None
        """The server's last welcome (None before the first)."""
        self.stats = ClientStats()
        self.in_flight: dict[int, float] = {}
        self._refused: set[int] = set()
        """Frames the server answered with an error (done, counted as rejected), its ack not yet seen."""
        self._acked = asyncio.Event()
        self._receiver: asyncio.Task[None] | None = None
        self.closed_code: int | None = None
        self.closed_reason = ""

    async def __aenter__(self) -> RobotClient:
        await self.connect()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close(bye=exc[0] is None)

    @property
    def welcome(self) -> dict[str, Any]:
        """The last welcome as a map (empty before the first)."""
        return self.session.to_json() if self.session is not None else {}

    @property
    def last_seq(self) -> int:
        return self.session.last_seq if self.session is not None else -1

    def _hello(self) -> dict[str, Any]:
        """The hello to send: a reconnect continues its session."""
        sid = self.session.session_id if self.session is not None else None
        if isinstance(self.hello, Hello):
            return (replace(self.hello, session_id=sid) if sid else self.hello).to_json()
        hello = dict(self.hello)
        if sid:
            hello["session_id"] = sid
        return hello

    def _stream_url(self, url: str) -> str:
        base = ws_url(url).rstrip("/")
        return base if "/api/v1/robots/" in base else f"{base}/api/v1/robots/{self.robot_id}/stream"

    def next_url(self) -> str:
        """Move on to the next of ``urls`` (after a failed connect): with several replicas, another one."""
        self._home = (self._home + 1) % len(self.urls)
        self.url = self.urls[self._home]
        return self.url

    async def connect(self) -> dict[str, Any]:
        """Open the websocket, send hello, wait for welcome (raises ClientError on refusal). A replica that
        does not own the map closes with 4307 and the owner's URL: the hello goes there."""
        for _ in range(MAX_REDIRECTS + 1):
            try:
                return await self._connect_once()
            except _Redirect as r:
                log.info("the map is served at %s: following", r.url)
                self.stats.redirects += 1
                self.url = self._stream_url(r.url)
        raise ClientError(f"more than {MAX_REDIRECTS} redirects (close {CLOSE_REDIRECT}); last to {self.url}")

    async def _connect_once(self) -> dict[str, Any]:
        headers = {"Authorization": f"Bearer {self.api_key}"} if self.api_key else None
        try:
            self.ws = await websockets.connect(
                self.url, additional_headers=headers, max_size=self.max_message_bytes, compression=None, open_timeout=10
            )
        except InvalidStatus as exc:
            raise ClientError(f"{self.url}: server answered HTTP {exc.response.status_code}") from exc
        except InvalidURI as exc:
            raise ClientError(f"{self.url} is not a valid websocket address: {exc}") from exc
        except InvalidHandshake as exc:
            # e.g. a connection that a dying server had accepted and then dropped mid-handshake
            raise ClientError(f"{self.url}: websocket handshake failed: {exc}") from exc
        except (OSError, TimeoutError, ValueError) as exc:
            raise ClientError(f"{self.url}: cannot connect: {exc}") from exc
        try:
            await self.ws.send(pack(self._hello()))
            while True:
                raw = await asyncio.wait_for(self.ws.recv(), 30)
                reply = read_reply(unpack(raw if isinstance(raw, bytes) else raw.encode()))
                if isinstance(reply, Welcome):
                    self.session = reply
                    break
                if isinstance(reply, ErrorMsg) and reply.code != "not_owner":  # not_owner: the close follows
                    raise ClientError(f"server refused hello: {reply.code}: {reply.message}")
        except ProtocolError as exc:
            raise ClientError(f"the server's answer to hello is not one: {exc}") from exc
        except ConnectionClosed as exc:
            if exc.rcvd is not None and exc.rcvd.code == CLOSE_REDIRECT and exc.rcvd.reason:
                with contextlib.suppress(Exception):
                    await self.ws.close()
                raise _Redirect(exc.rcvd.reason) from None
            why = f"{exc.rcvd.code} {exc.rcvd.reason}" if exc.rcvd else "no close frame"
            raise ClientError(f"server closed the connection: {why}") from exc
        except TimeoutError as exc:
            raise ClientError("no welcome from the server within 30 s") from exc
        self.in_flight.clear()
        self._refused.clear()
        self._receiver = asyncio.create_task(self._receive())
        return self.welcome

    async def _receive(self) -> None:
        assert self.ws is not None
        try:
            async for raw in self.ws:
                if not isinstance(raw, bytes):
                    continue
                try:
                    reply = read_reply(unpack(raw))
                except ProtocolError as exc:
                    log.warning("ignored a server message that is not one: %s", exc)
                    continue
                if isinstance(reply, Ack):
                    self._on_ack(reply)
                elif isinstance(reply, ErrorMsg):
                    self.stats.errors.append(reply)
                    log.warning("server error for seq %s: %s: %s", reply.seq, reply.code, reply.message)
                    self._on_error(reply)
        except ConnectionClosed as exc:
            if exc.rcvd is not None:
                self.closed_code, self.closed_reason = exc.rcvd.code, exc.rcvd.reason
        finally:
            self._acked.set()

    def _on_error(self, err: ErrorMsg) -> None:
        """An error for a frame in flight: the server refused it, so it is done (never resent)."""
        seq = err.seq
        if seq is None or self.in_flight.pop(seq, None) is None:
            return
        if len(self._refused) >= 1024:
            self._refused.clear()
        self._refused.add(seq)
        self.stats.rejected += 1
        self._acked.set()

    def _on_ack(self, ack: Ack) -> None:
        seq = ack.seq
        sent = self.in_flight.pop(seq, None)
        status = ack.status
        st = self.stats
        if seq in self._refused:
            self._refused.discard(seq)
            if status is AckStatus.REJECTED:  # counted with its error
                if self.on_ack is not None:
                    self.on_ack(ack)
                self._acked.set()
                return
        if status is AckStatus.ACCEPTED:
            st.accepted += 1
            st.events.extend(ack.events or [])
            if ack.latency_ms is not None:
                st.latency_ms.append(ack.latency_ms)
        elif status is AckStatus.DROPPED:
            st.dropped += 1
        elif status is AckStatus.REJECTED:
            st.rejected += 1
        elif status is AckStatus.DUPLICATE:
            st.duplicate += 1
        if sent is not None:
            st.rtt_ms.append((time.perf_counter() - sent) * 1000.0)
        if self.on_ack is not None:
            self.on_ack(ack)
        self._acked.set()

    @property
    def connected(self) -> bool:
        return self.ws is not None and self._receiver is not None and not self._receiver.done()

    async def send(self, message: Outgoing | bytes, seq: int | None = None) -> None:
        """Send a message (its map, a :class:`FrameMsg`, or packed bytes: then ``seq`` names the frame)."""
        if self.ws is None:
            raise ClientError("not connected")
        data = message if isinstance(message, bytes) else pack(message)
        if seq is None and isinstance(message, FrameMsg):
            seq = message.seq
        elif seq is None and isinstance(message, Mapping) and message.get("type") == FrameMsg.TYPE:
            seq = int(message["seq"])
        if seq is not None:
            self.in_flight[seq] = time.perf_counter()
            self.stats.sent += 1
        await self.ws.send(data)

    async def wait_window(self, window: int, timeout: float = 60.0) -> None:
        """Block while ``window`` frames or more are unacknowledged."""
        deadline = time.monotonic() + timeout
        while len(self.in_flight) >= window and self.connected:
            self._acked.clear()
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise ClientError(f"no ack for {timeout:.0f} s ({len(self.in_flight)} frames in flight)")
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._acked.wait(), remaining)

    async def drain(self, timeout: float = 60.0) -> None:
        await self.wait_window(1, timeout)

    async def close(self, bye: bool = True) -> None:
        if self.ws is None:
            return
        with contextlib.suppress(Exception):
            if bye and self.connected:
                await self.drain(30.0)
                await self.ws.send(pack(Bye()))
        with contextlib.suppress(Exception):
            await self.ws.close()
        if self._receiver is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._receiver, 10)
        self.ws = None


Sendable = Outgoing | tuple[int, bytes]
"""A frame to stream: a :class:`FrameMsg`, its map, or ``(seq, packed bytes)``."""


async def stream_frames(
    client: RobotClient,
    frames: Iterable[Sendable],
    rate_hz: float | None = None,
    window: int | None = 4,
    resend: bool = True,
    reconnect_s: float = 60.0,
    progress: Callable[[int], None] | None = None,
) -> ClientStats:
    """Send every frame (:data:`Sendable`) at ``rate_hz`` (None: as fast as the window allows), at most
    ``window`` unacknowledged (None: do not wait for acks, like a camera). Reconnects for up to
    ``reconnect_s`` after a lost connection. Returns the client's stats."""
    period = 1.0 / rate_hz if rate_hz else 0.0
    next_t = time.perf_counter()

    def seq_of(item: Sendable) -> int:
        if isinstance(item, tuple):
            return int(item[0])
        return item.seq if isinstance(item, FrameMsg) else int(item["seq"])

    source = iter(frames)
    retry: deque[Sendable] = deque()
    unacked: dict[int, Sendable] = {}  # sent, not yet acknowledged (for resend)
    done = 0
    while True:
        resent = bool(retry)
        item = retry.popleft() if retry else next(source, None)
        if item is None:
            break
        seq = seq_of(item)
        if seq <= client.last_seq and not resent:
            continue  # mapped in an earlier connection of this session
        try:
            if window is not None:
                await client.wait_window(window)
            if not client.connected:
                raise ConnectionError(f"connection lost ({client.closed_code} {client.closed_reason})")
            if period:
                delay = next_t - time.perf_counter()
                if delay > 0:
                    await asyncio.sleep(delay)
                next_t = max(next_t + period, time.perf_counter() - period)
            if isinstance(item, tuple):
                await client.send(item[1], seq)
            else:
                await client.send(item)
            if resend:
                unacked[seq] = item
                if len(unacked) > 64:
                    for k in [k for k in unacked if k not in client.in_flight]:
                        del unacked[k]
        except (ConnectionError, ConnectionClosed, ClientError, OSError) as exc:
            lost = {k: v for k, v in unacked.items() if k in client.in_flight}
            lost.update((seq_of(v), v) for v in retry)  # frames still waiting from an earlier reconnect
            await reconnect(client, reconnect_s, exc)
            if resend:
                # Frames not acked when the connection went (this one included), sent again: those the server
                # had mapped (up to the welcome's last_seq) are acked as duplicates, so each frame gets its ack.
                lost[seq] = item
                retry = deque(v for _, v in sorted(lost.items()))
                unacked.clear()
            continue
        done += 1
        if progress is not None:
            progress(done)
    with contextlib.suppress(ClientError):
        await client.drain()
    return client.stats


async def reconnect(client: RobotClient, within_s: float, cause: BaseException) -> None:
    """Reconnect (with backoff) for up to ``within_s``; raises ClientError when that fails."""
    deadline = time.monotonic() + within_s
    delay = 0.2
    log.warning("connection lost (%s); reconnecting", cause)
    with contextlib.suppress(Exception):
        await client.close(bye=False)
    while True:
        try:
            await client.connect()
            client.stats.reconnects += 1
            sid = client.session.session_id if client.session is not None else None
            log.warning("reconnected: session %s continues after seq %s", sid, client.last_seq)
            return
        except ClientError as exc:
            if time.monotonic() + delay > deadline:
                raise ClientError(f"could not reconnect within {within_s:.0f} s: {exc}") from exc
            client.next_url()  # with several replicas: try the next (one alone: the same again)
            await asyncio.sleep(delay)
            delay = min(delay * 2, 2.0)


# ------------------------------------------------------------------ REST (stdlib only)
def _http_base(url: str) -> str:
    base = ws_url(url).split("/api/v1")[0].rstrip("/")
    return base.replace("ws://", "http://", 1).replace("wss://", "https://", 1)


def rest(
    url: str,
    method: str,
    path: str,
    api_key: str | None = None,
    body: Any = None,
    files: dict[str, tuple[str, bytes]] | None = None,
    fields: dict[str, str] | None = None,
) -> Any:
    """A REST call to the service (JSON in/out; ``files`` + ``fields`` send multipart). Raises
    ClientError with the server's error message on 4xx/5xx."""
    headers = {"Accept": "application/json"}
    if api_key:
        headers["Authorization"] = f"Bearer {api_key}"
    data = None
    if files is not None:
        boundary = uuid.uuid4().hex
        parts = []
        for name, value in (fields or {}).items():
            parts.append(f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"\r\n\r\n{value}\r\n'.encode())
        for name, (filename, content) in files.items():
            parts.append(
                f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"; filename="{filename}"\r\n'
                "Content-Type: application/octet-stream\r\n\r\n".encode()
                + content
                + b"\r\n"
            )
        data = b"".join(parts) + f"--{boundary}--\r\n".encode()
        headers["Content-Type"] = f"multipart/form-data; boundary={boundary}"
    elif body is not None:
        data = json.dumps(body).encode()
        headers["Content-Type"] = "application/json"
    req = urllib.request.Request(_http_base(url) + path, data=data, method=method, headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=30) as resp:
            payload = resp.read()
    except urllib.error.HTTPError as exc:
        text = exc.read().decode(errors="replace")
        try:
            err = json.loads(text)["error"]
            raise ClientError(f"{method} {path}: HTTP {exc.code} {err['code']}: {err['message']}", exc.code) from exc
        except (ValueError, KeyError, TypeError):
            raise ClientError(f"{method} {path}: HTTP {exc.code}: {text[:300]}", exc.code) from exc
    except urllib.error.URLError as exc:
        raise ClientError(f"{method} {path}: cannot reach {_http_base(url)}: {exc.reason}") from exc
    except (OSError, ValueError) as exc:  # e.g. a port out of range, a connection reset
        raise ClientError(f"{method} {path}: cannot reach {_http_base(url)}: {exc}") from exc
    if not payload:
        return None
    try:
        return json.loads(payload)
    except ValueError:
        return payload


def get_map(url: str, name: str, api_key: str | None = None) -> dict[str, Any] | None:
    """The server's map of that name (or id), or None when it has none."""
    try:
        found: dict[str, Any] = rest(url, "GET", f"/api/v1/maps/{name}", api_key)
    except ClientError as exc:
        if exc.status == 404:
            return None
        raise
    return found
