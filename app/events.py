"""The service's event bus and the events it carries: :class:`EventBus` fans map events out to the dashboard's
websockets and to in-process listeners (the 3D view); :func:`event_json` is a ``landmark`` event's JSON."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable
from typing import Any

from engine.registration import LandmarkEvent
from engine.registration.serialize import landmark_core

log = logging.getLogger("semmap.service")


Listener = Callable[[dict[str, Any]], None]


class EventBus:
    """Fan-out of map events: to dashboard websockets (JSON, bounded per subscriber: slow ones miss events)
    and to in-process listeners such as the 3D view.

    A listener is called in the publisher's thread (a robot's worker, a request's) right after the change
    was committed, so it must be quick and thread-safe. Besides the JSON events it gets the in-process
    ones (:meth:`publish_local`), which may hold arrays and never leave the process."""

    def __init__(self) -> None:
        self._subs: set[asyncio.Queue[dict[str, Any]]] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._listeners: list[Listener] = []
        self._taps: list[Listener] = []

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop

    def subscribe(self) -> asyncio.Queue[dict[str, Any]]:
        q: asyncio.Queue[dict[str, Any]] = asyncio.Queue(maxsize=1000)
        self._subs.add(q)
        return q

    def unsubscribe(self, q: asyncio.Queue[dict[str, Any]]) -> None:
        self._subs.discard(q)

    def _deliver(self, message: dict[str, Any]) -> None:
        for q in list(self._subs):
            with contextlib.suppress(asyncio.QueueFull):
                q.put_nowait(message)

    def listen(self, listener: Listener) -> None:
        self._listeners = [*self._listeners, listener]

    def unlisten(self, listener: Listener) -> None:
        self._listeners = [x for x in self._listeners if x != listener]  # bound methods: equal, not identical

    def tap(self, listener: Listener) -> None:
        """Also call ``listener`` with every JSON event (not the in-process ones; it does not count as a
        listener for :attr:`has_listeners`): how the events reach other replicas (:mod:`app.relay`)."""
        self._taps = [*self._taps, listener]

    def untap(self, listener: Listener) -> None:
        self._taps = [x for x in self._taps if x != listener]

    @property
    def has_listeners(self) -> bool:
        """Whether an in-process listener is there (so the in-process events are worth making)."""
        return bool(self._listeners)

    def publish(self, message: dict[str, Any]) -> None:
        """A JSON event, to the websockets and the listeners. Thread-safe."""
        self.publish_local(message)
        for tap in self._taps:
            try:
                tap(message)
            except Exception:
                log.exception("event tap %r failed on a %r event", tap, message.get("type"))
        if self._loop is None or not self._subs:
            return
        with contextlib.suppress(RuntimeError):  # loop closed at shutdown
            self._loop.call_soon_threadsafe(self._deliver, message)

    def publish_local(self, message: dict[str, Any]) -> None:
        """An event for the in-process listeners only. Thread-safe."""
        for listener in self._listeners:
            try:
                listener(message)
            except Exception:  # a listener's failure must not fail the frame or the request that published
                log.exception("event listener %r failed on a %r event", listener, message.get("type"))


def event_json(e: LandmarkEvent, db_id: int | None, map_id: int) -> dict[str, Any]:
    """A ``landmark`` event as the events websocket, the 3D view and the acks take it: the shared landmark
    JSON (:func:`engine.registration.serialize.landmark_core`) with the event's ``kind`` and ``reason``,
    ``id`` the database's (``db_id``) and the registrar's as ``engine_id``, and the class under ``class``
    only (the events' spelling)."""
    core = landmark_core(e.landmark)
    return {
        "kind": e.kind.value,
        "id": db_id,
        "engine_id": core["id"],
        "map_id": map_id,
        "class": core["class"],
        "state": core["state"],
        "reason": e.reason,
        "footprint": core["footprint"],
        "z_min": core["z_min"],
        "z_max": core["z_max"],
        "confidence": core["confidence"],
    }
