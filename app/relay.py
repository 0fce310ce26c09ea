"""Live events across replicas: on PostgreSQL, every JSON event this replica publishes (landmark changes,
robot status and poses, query goals, new grids) is also sent with ``NOTIFY semmap_events``, and the events other
replicas send are published on this replica's bus, so every dashboard and 3D view sees every robot
whichever server it streams to. PostgreSQL is the only broker a deployment needs.

Events are batched into notifications of at most :data:`MAX_PAYLOAD` bytes (PostgreSQL's limit is 8000);
an event larger than that alone is dropped with a warning. A replica that loses its database connection
reconnects and misses what was sent meanwhile (dashboards reload the map from the REST API on reconnect).
"""

from __future__ import annotations

import contextlib
import json
import logging
import queue
import threading
from collections.abc import Callable
from typing import Any

from sqlalchemy import Engine

from app.events import EventBus

log = logging.getLogger("semmap.relay")
CHANNEL = "semmap_events"
MAX_PAYLOAD = 7900
RELAYED = ("landmark", "robot", "pose", "query", "grid")
"""The event types sent to the other replicas (the in-process ``view`` events stay in their process)."""


class PgRelay:
    def __init__(
        self, engine: Engine, bus: EventBus, origin: str, on_grid: Callable[[int], None] | None = None
    ) -> None:
        self.conninfo = engine.url.set(drivername="postgresql").render_as_string(hide_password=False)
        self.bus = bus
        self.origin = origin
        self.on_grid = on_grid
        """Called (in the relay's listening thread) with the map id of another replica's ``grid`` event."""
        self._out: queue.Queue[dict[str, Any] | None] = queue.Queue(maxsize=10_000)
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._sender = threading.Thread(target=self._send_loop, name="semmap-relay-send", daemon=True)
        self._listener = threading.Thread(target=self._listen_loop, name="semmap-relay-listen", daemon=True)
        bus.tap(self._on_event)
        self._sender.start()
        self._listener.start()

    def wait_listening(self, timeout: float) -> bool:
        """Whether the relay is listening (used at start-up, so the first events of others are not missed)."""
        return self._ready.wait(timeout)

    def _on_event(self, message: dict[str, Any]) -> None:
        if threading.current_thread() is self._listener or message.get("type") not in RELAYED:
            return  # an event from another replica is not sent back; in-process ones never leave
        try:
            self._out.put_nowait(message)
        except queue.Full:
            log.warning("events for other replicas are backing up: one dropped")

    # ------------------------------------------------------------------ sending
    def _send_loop(self) -> None:
        import psycopg

        conn = None
        while not self._stop.is_set():
            first = self._out.get()
            if first is None:
                break
            batch = [first]
            while len(batch) < 200:
                try:
                    more = self._out.get_nowait()
                except queue.Empty:
                    break
                if more is None:
                    self._stop.set()
                    break
                batch.append(more)
            for payload in _payloads(self.origin, batch):
                for attempt in range(2):
                    try:
                        if conn is None or conn.closed:
                            conn = psycopg.connect(self.conninfo, autocommit=True, connect_timeout=10)
                        conn.execute("SELECT pg_notify(%s, %s)", (CHANNEL, payload))
                        break
                    except Exception as exc:
                        conn = None
                        if attempt:
                            log.warning("events not sent to the other replicas: %s", exc)
        if conn is not None:
            conn.close()

    # ------------------------------------------------------------------ receiving
    def _listen_loop(self) -> None:
        import psycopg

        delay = 0.5
        while not self._stop.is_set():
            try:
                with psycopg.connect(self.conninfo, autocommit=True, connect_timeout=10) as conn:
                    conn.execute(f"LISTEN {CHANNEL}")
                    self._ready.set()
                    delay = 0.5
                    while not self._stop.is_set():
                        for note in conn.notifies(timeout=0.5):
                            self._deliver(note.payload)
            except Exception as exc:
                if self._stop.is_set():
                    return
                log.warning("listening for other replicas' events failed (%s); again in %.1f s", exc, delay)
                self._stop.wait(delay)
                delay = min(delay * 2, 10.0)

    def _deliver(self, payload: str) -> None:
        try:
            body = json.loads(payload)
        except ValueError:
            return
        if not isinstance(body, dict) or body.get("o") == self.origin:
            return
        for event in body.get("e", []):
            if isinstance(event, dict):
                if event.get("type") == "grid" and self.on_grid is not None and isinstance(event.get("map_id"), int):
                    try:
                        self.on_grid(event["map_id"])
                    except Exception:
                        log.exception("map %s: another replica's new grid could not be applied", event.get("map_id"))
                self.bus.publish(event)

    def close(self) -> None:
        self._stop.set()
        self.bus.untap(self._on_event)
        with contextlib.suppress(queue.Full):
            self._out.put_nowait(None)
        self._sender.join(timeout=5)
        self._listener.join(timeout=5)


def _payloads(origin: str, events: list[dict[str, Any]]) -> list[str]:
    """The events as notification payloads of at most MAX_PAYLOAD bytes each."""
    head = json.dumps({"o": origin, "e": []})[:-2]
    out: list[str] = []
    parts: list[str] = []
    size = len(head) + 2
    for event in events:
        try:
            text = json.dumps(event, separators=(",", ":"), default=_plain)
        except (TypeError, ValueError):
            continue
        n = len(text.encode())
        if n + len(head) + 2 > MAX_PAYLOAD:
            log.warning("a %r event of %d bytes is too large for the other replicas: not sent", event.get("type"), n)
            continue
        if parts and size + n + 1 > MAX_PAYLOAD:
            out.append(head + ",".join(parts) + "]}")
            parts, size = [], len(head) + 2
        parts.append(text)
        size += n + 1
    if parts:
        out.append(head + ",".join(parts) + "]}")
    return out


def _plain(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(type(value).__name__)
