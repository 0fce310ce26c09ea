"""The service's state: the database, one engine worker per map (:class:`MapWorker`: its registrar and
lock), the connected robots' streams (:class:`app.robot_stream.RobotStream`, where the threads are described)
and the event bus (:mod:`app.events`). :class:`Service` is what the app's lifespan owns.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

from sqlalchemy import select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from app.auth import Keys
from app.db.core import make_engine, prepare, session_factory
from app.db.models import MapRow, RobotRow, SessionRow, utcnow
from app.db.store import EventWrite, load_map_landmarks, map_from_row, persist_events, registrar_state
from app.events import EventBus, event_json
from app.evidence import Evidence
from app.leases import Lease, LeaseLost, Leases, MapMissing, SqliteLock
from app.metrics import Metrics
from app.protocol import LEASE_LOST, Close, Hello, Limits, Reply, Welcome
from app.relay import PgRelay
from app.robot_stream import RobotStream, _EndedStream
from app.settings import Settings
from engine.occupancy import OccupancyMap
from engine.registration import LandmarkEvent, Registrar, RegistrarConfig
from engine.registration.config import parse_confirm_rule, per_class_confirm, uniform_config
from engine.registration.doorways import Doorways

if TYPE_CHECKING:
    from app.detector import ServerDetector

log = logging.getLogger("semmap.service")


class MapGone(LookupError):
    """The map a robot says hello to is no longer in the database (deleted meanwhile)."""


class MapWorker:
    """One map's registrar, loaded from the database, and the two locks that order its work.

    ``lock`` serialises the registrar: a frame is registered, or a correction applied, under it. ``commit_lock``
    orders the database writes: it is taken while ``lock`` is still held and kept through the commit, so writes
    commit in the order the registrar made them while the next frame is already registered (robots on one map do
    not wait on the database's latency for each other's registration). A failed write marks the engine stale: the
    frames registered after it are refused unwritten, and the next registration first reloads the registrar from
    the database, so the two never disagree."""

    def __init__(self, service: Service, map_id: int, lease: Lease) -> None:
        self.service = service
        self.map_id = map_id
        self.lease = lease
        self.lock = threading.RLock()
        self.commit_lock = threading.Lock()
        self.generation = 0
        """Grows at each failed write: a frame registered in an older generation is not written."""
        self._stale = False
        self._load()
        log.info("map %d: engine loaded %d stored landmarks", map_id, len(self.db_ids))

    def _load(self) -> None:
        with self.service.sessions() as db:
            rows = load_map_landmarks(db, self.map_id)
            cfg = self.service.registrar_config
            row = db.get(MapRow, self.map_id)
            doorways = self.service.doorways(map_from_row(row) if row is not None else None)
            self.registrar = (
                Registrar.from_state(registrar_state(rows), cfg, doorways) if rows else Registrar(cfg, doorways)
            )
            self.db_ids: dict[int, int] = {r.engine_id: r.id for r in rows}
            self._engine_ids = {v: k for k, v in self.db_ids.items()}
        self._flushed: dict[int, float] = {}
        self._stale = False

    def invalidate(self) -> None:
        """A write failed: frames registered so far are not written, and the registrar is reloaded from the
        database before the next registration (caller holds ``commit_lock``)."""
        self.generation += 1
        self._stale = True

    def begin(self) -> int:
        """Start a registration (caller holds ``lock``): back to what the database holds if a write failed
        (reloaded under ``commit_lock``, so no write is in flight meanwhile), and the generation to check before
        its write (a failure after this point makes the registration's write void)."""
        generation = self.generation
        if self._stale:
            with self.commit_lock:
                self._reload()
            generation = self.generation
        return generation

    def _reload(self) -> None:
        log.warning("map %d: reloading the engine from the database after a failed write", self.map_id)
        self._load()

    def prepare_writes(self, events: list[LandmarkEvent]) -> list[EventWrite]:
        """What ``events`` write, with the registrar's records as they are now (caller holds ``lock``)."""
        now = time.monotonic()
        every = self.service.settings.landmark_flush_s
        writes = []
        for e in events:
            lid = e.landmark.id
            due = (
                e.kind.value != "updated"
                or e.reason not in ("observed", "missed")
                or lid not in self.db_ids
                or now - self._flushed.get(lid, 0.0) >= every
            )
            if due:
                self._flushed[lid] = now
            record = self.registrar.landmark_record(lid)
            writes.append(EventWrite(e.kind.value, e.landmark, e.reason, e.stamp_ns, record, points=due))
        return writes

    def commit_writes(
        self,
        db: Session,
        events: list[LandmarkEvent],
        writes: list[EventWrite],
        session_id: int | None,
        actor: str = "engine",
    ) -> list[dict[str, Any]]:
        """Persist prepared writes (caller holds ``commit_lock`` and commits; on a failed commit it calls
        :meth:`invalidate`); returns the events as JSON with database ids. Raises LeaseLost, writing nothing,
        when another replica has taken the map over."""
        self.service.leases.fence(db, self.lease)
        rows = persist_events(db, self.map_id, session_id, writes, actor)
        db.flush()
        for engine_id, row in rows.items():
            self.db_ids[engine_id] = row.id
            self._engine_ids[row.id] = engine_id
        return [event_json(e, self.db_ids.get(e.landmark.id), self.map_id) for e in events]

    def flush_all(self) -> None:
        """Save every landmark's current fused points (at shutdown; not after a failed write, whose
        registrar is ahead of the database)."""
        with self.lock, self.commit_lock, self.service.sessions.begin() as db:
            if self._stale:
                return
            self.service.leases.fence(db, self.lease)
            lms = self.registrar.landmarks(include_retired=True)
            writes = [
                EventWrite("updated", lm, "flush", lm.last_seen_ns, self.registrar.landmark_record(lm.id)) for lm in lms
            ]
            persist_events(db, self.map_id, None, writes)

    def engine_id(self, db_id: int) -> int:
        with self.lock:
            return self._engine_ids[db_id]

    def correct(
        self,
        action: Callable[[Registrar], list[LandmarkEvent]],
        actor: str,
        also: Callable[[Session, list[dict[str, Any]]], None] | None = None,
    ) -> list[dict[str, Any]]:
        """Apply an operator correction to the registrar and the database, atomically for both views; ``also``
        writes more in the same transaction (the operator's notes), given the correction's events. An ``action``
        that raises has changed nothing (corrections find their landmark before they change it)."""
        with self.lock, self.commit_lock:  # no frame's write in flight: the correction sees the stored state
            if self._stale:
                self._reload()
            events = action(self.registrar)
            try:
                writes = self.prepare_writes(events)
                with self.service.sessions.begin() as db:
                    out = self.commit_writes(db, events, writes, None, actor)
                    if also is not None:
                        also(db, out)
            except Exception:
                self.invalidate()
                self._reload()
                raise
            for e in out:
                self.service.bus.publish({"type": "landmark", **e})
        return out


class Service:
    """Everything the app's lifespan owns."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.engine = make_engine(settings.database_url, idle_transaction_s=settings.lease_s)
        sqlite_file = settings.sqlite_path()
        self._sqlite_lock = SqliteLock(sqlite_file) if sqlite_file is not None else None
        self.schema = prepare(self.engine, upgrade=True)
        self.sessions: sessionmaker[Session] = session_factory(self.engine)
        self.metrics = Metrics(self.frame_counts, lambda: len(self._streams))
        self.bus = EventBus()
        self.evidence = Evidence(self.sessions)
        self.detector = load_detector(settings)
        self.registrar_config = registrar_config(settings, self.detector.class_confirm if self.detector else None)
        self.detector_name = "edge" if self.detector is None else settings.detector
        self._maps: dict[int, MapWorker] = {}
        self._maps_lock = threading.Lock()
        self._map_gates: dict[int, threading.Lock] = {}
        self._map_loading: dict[int, threading.Lock] = {}
        self._grids_pending: set[int] = set()  # maps whose grid another replica replaced while they loaded here
        self._streams: dict[str, RobotStream] = {}
        self._ended: dict[str, _EndedStream] = {}
        self._streams_lock = threading.Lock()
        self.started_at = time.time()
        self.leases = Leases(self.engine, settings.public_url(), settings.lease_s, self.lease_lost)
        self.relay: PgRelay | None = None
        if self.engine.dialect.name == "postgresql":  # events of robots on other replicas (app.relay)
            self.relay = PgRelay(self.engine, self.bus, self.leases.replica_id, self.grid_changed_elsewhere)
            if not self.relay.wait_listening(10.0):
                log.warning("not yet listening for other replicas' events (still trying)")
        self.keys = Keys(self.sessions, settings.host, settings.allow_dev_mode)
        self.limits = Limits(
            settings.max_detections, settings.max_mask_megapixels, settings.max_camera_width, settings.max_camera_height
        )
        self.viewer: Any = None
        from app.query import MapQueries

        self.queries = MapQueries()

    def map_worker(self, map_id: int) -> MapWorker:
        """The map's engine, loaded here once this replica holds the map's lease (taken now if free).
        Raises NotOwner (another live replica owns it) or MapGone (no such map)."""
        with self._maps_lock:
            worker = self._maps.get(map_id)
            if worker is not None:
                return worker
            loading = self._map_loading.setdefault(map_id, threading.Lock())
            self._grids_pending.discard(map_id)
        with loading:  # one load per map; other maps (and hellos on them) do not wait for it
            with self._maps_lock:
                worker = self._maps.get(map_id)
            if worker is not None:
                return worker
            try:
                lease = self.leases.acquire(map_id)
            except MapMissing:
                raise MapGone(map_id) from None
            try:
                worker = MapWorker(self, map_id, lease)
            except Exception:
                self.leases.release(map_id)
                raise
            with self._maps_lock:
                self._maps[map_id] = worker
            if map_id in self._grids_pending:  # replaced elsewhere while it loaded (grid_changed_elsewhere)
                self._grids_pending.discard(map_id)
                self.grid_changed_elsewhere(map_id)
            return worker

    def lease_lost(self, lease: Lease) -> None:
        """Another replica took the map over (the heartbeat or a write found out, :class:`app.leases.LeaseLost`):
        forget the engine loaded with ``lease`` and send its robots away (4409)."""
        with self._maps_lock:
            worker = self._maps.get(lease.map_id)
            if worker is not None and worker.lease == lease:
                del self._maps[lease.map_id]
        self.leases.drop(lease.map_id, lease)
        with self._streams_lock:
            moved = [s for s in self._streams.values() if s.map.lease == lease]
        if moved:
            log.warning("map %d: lease lost; closing %d robot connection(s)", lease.map_id, len(moved))
        for stream in moved:
            stream.close_connection(LEASE_LOST)

    def doorways(self, grid: OccupancyMap | None) -> Doorways | None:
        """Door placement on a map's grid (None without a grid, or with ``registrar_doorways`` off)."""
        return Doorways(grid) if grid is not None and self.settings.registrar_doorways else None

    def map_grid_changed(self, map_id: int, grid: OccupancyMap) -> None:
        """A map's occupancy grid was replaced here: its live registrar places doors on the new one, and the
        dashboards, the 3D views and the other replicas are told (a ``grid`` event; the map's owner, if another
        replica, reloads it: :meth:`grid_changed_elsewhere`)."""
        self._apply_grid(map_id, grid)
        self.bus.publish({"type": "grid", "map_id": map_id})

    def grid_changed_elsewhere(self, map_id: int) -> None:
        """Another replica replaced the map's grid: the engine loaded here (if any) takes it from the database."""
        with self._maps_lock:
            held = map_id in self._maps
            if not held and map_id in self._map_loading:  # loading now (or before): applied once it is in
                self._grids_pending.add(map_id)
        if not held:
            return
        with self.sessions() as db:
            row = db.get(MapRow, map_id)
            grid = map_from_row(row) if row is not None else None
        if grid is not None:
            self._apply_grid(map_id, grid)
            log.info("map %d: a grid uploaded through another replica now places its doors", map_id)

    def _apply_grid(self, map_id: int, grid: OccupancyMap) -> None:
        with self._maps_lock:
            worker = self._maps.get(map_id)
        if worker is not None:
            with worker.lock:
                worker.registrar.doorways = self.doorways(grid)

    def forget_map(self, map_id: int) -> None:
        with self._maps_lock:
            self._maps.pop(map_id, None)
        self.leases.drop(map_id)

    def map_gate(self, map_id: int) -> threading.Lock:
        """The lock that makes a robot's hello on a map and the map's deletion exclusive: a hello either
        finds the map and registers its stream (then the deletion sees the robot), or finds it gone."""
        with self._maps_lock:
            return self._map_gates.setdefault(map_id, threading.Lock())

    # ----------------------------------------------------------- robot streams
    @property
    def streams(self) -> Mapping[str, RobotStream]:
        """The connected robots' streams, by robot id (read-only: :meth:`attach_stream` and
        :meth:`detach_stream` change it)."""
        return MappingProxyType(self._streams)

    @property
    def last_stats(self) -> dict[str, dict[str, Any]]:
        """The disconnected robots' last session numbers (``map_id``, ``session_id`` and the counters of
        :meth:`StreamStats.summary`), by robot id; made on each read."""
        with self._streams_lock:
            ended = dict(self._ended)
        return {rid: e.summary() for rid, e in ended.items()}

    def attach_stream(
        self, robot_id: str, map_id: int, hello: Hello, send: Callable[[Reply | Close], None]
    ) -> tuple[RobotStream, Welcome]:
        """Open (or resume) the robot's session on the map and register its stream, under the map's gate;
        returns the stream and the welcome for the robot. A stream of this robot still registered (a
        reconnect that beat the old connection's timeout) is closed first: the new one wins. Raises
        MapGone when the map was deleted meanwhile, NotOwner when another replica owns the map."""
        old = self._streams.get(robot_id)
        if old is not None:
            old.close(True)
        with self.map_gate(map_id):
            self.map_worker(map_id)  # the lease first: a robot of a map owned elsewhere opens no session here
            try:
                session, resumed = self.open_session(robot_id, map_id, hello)
            except MapGone:
                self.forget_map(map_id)
                raise
            stream = RobotStream(self, robot_id, hello, session, send)
            with self._streams_lock:
                self._streams[robot_id] = stream
        welcome = Welcome(session.id, map_id, session.last_seq, resumed, self.settings.queue_frames, self.detector_name)
        return stream, welcome

    def detach_stream(self, stream: RobotStream, end_session: bool = False) -> None:
        """The robot's connection is gone (or said bye: ``end_session``): finish what its stream has queued,
        keep its numbers for ``/robots`` and ``/metrics``, and unregister it unless a newer connection of
        the robot has replaced it."""
        stream.close(True)
        try:
            if end_session:
                self.end_session(stream.session_id)
        finally:
            with self._streams_lock:
                self._ended[stream.robot_id] = _EndedStream(stream.map_id, stream.session_id, stream.stats)
                replaced = self._streams.get(stream.robot_id) is not stream
                if not replaced:
                    del self._streams[stream.robot_id]
            if not replaced:  # dashboards see it leave (a reconnect's new stream goes on as the robot)
                self.bus.publish(
                    {"type": "robot", "robot_id": stream.robot_id, "map_id": stream.map_id,
                     "session_id": stream.session_id, "connected": False, **stream.stats.summary()}
                )  # fmt: skip

    def frame_counts(self) -> Iterator[tuple[str, dict[str, int]]]:
        """Each robot's frames by outcome (:meth:`StreamStats.frame_counts`): a connected robot's session
        as it goes, a disconnected one's as it ended. ``/metrics`` exports them."""
        with self._streams_lock:
            live = {rid: s.stats for rid, s in self._streams.items()}
            ended = {rid: e.stats for rid, e in self._ended.items() if rid not in live}
        for rid, stats in {**ended, **live}.items():
            yield rid, stats.frame_counts()

    def delete_map(self, map_id: int) -> list[str]:
        """Delete the map with everything on it, unless robots are streaming to it: then nothing is
        deleted and their ids are returned. The map's lease is taken first (so no robot can start on it at another
        replica meanwhile); NotOwner when another replica owns it (the deletion is that replica's: it knows its
        robots)."""
        with self.map_gate(map_id):
            busy = sorted(s.robot_id for s in list(self._streams.values()) if s.map_id == map_id)
            if busy:
                return busy
            try:  # the lease first, so no other replica can take the map (and a robot to it) meanwhile
                lease = self.leases.acquire(map_id)  # NotOwner: the deletion is the owner's
            except MapMissing:
                return []
            with self.sessions.begin() as db:
                self.leases.fence(db, lease)
                row = db.get(MapRow, map_id)
                if row is not None:
                    db.delete(row)
            self.forget_map(map_id)
        return []

    def open_session(self, robot_id: str, map_id: int, hello: Hello) -> tuple[SessionRow, bool]:
        """Continue the session the hello names (if it is this robot's, on this map, and open), else end
        the robot's open sessions on this map and start a new one. Returns (session, resumed); raises
        MapGone when the map is not in the database."""
        try:
            return self._open_session(robot_id, map_id, hello)
        except IntegrityError:
            # Another connection of this robot added its robot row first: that row is there now.
            return self._open_session(robot_id, map_id, hello)

    def _open_session(self, robot_id: str, map_id: int, hello: Hello) -> tuple[SessionRow, bool]:
        with self.sessions.begin() as db:
            if db.get(MapRow, map_id) is None:
                raise MapGone(map_id)
            robot = db.get(RobotRow, robot_id)
            if robot is None:
                robot = RobotRow(id=robot_id, name=robot_id)
                db.add(robot)
            robot.last_seen_at = utcnow()
            row = None
            if hello.session_id is not None:
                row = db.scalars(
                    select(SessionRow).where(
                        SessionRow.id == hello.session_id,
                        SessionRow.robot_id == robot_id,
                        SessionRow.map_id == map_id,
                        SessionRow.ended_at.is_(None),
                    )
                ).first()
            if row is not None:
                row.hello = hello.raw
                return row, True
            db.execute(
                update(SessionRow)
                .where(SessionRow.robot_id == robot_id, SessionRow.map_id == map_id, SessionRow.ended_at.is_(None))
                .values(ended_at=utcnow())
            )
            db.flush()
            row = SessionRow(robot_id=robot_id, map_id=map_id, hello=hello.raw, last_seq=-1)
            db.add(row)
            db.flush()
            return row, False

    def end_session(self, session_id: int) -> None:
        with self.sessions.begin() as db:
            db.execute(update(SessionRow).where(SessionRow.id == session_id).values(ended_at=utcnow()))

    def map_by_name(self, name: str) -> MapRow | None:
        with self.sessions() as db:
            return db.scalars(select(MapRow).where(MapRow.name == name)).first()

    def robot_stats(self, robot_id: str) -> dict[str, Any] | None:
        """A robot's session numbers: the live stream's, else the last one's (``connected`` says which);
        None for a robot not seen since the service started."""
        stream = self._streams.get(robot_id)
        if stream is not None:
            return {
                "connected": True,
                "map_id": stream.map_id,
                "session_id": stream.session_id,
                "queued": stream.queued,
                **stream.stats.summary(),
            }
        ended = self._ended.get(robot_id)
        return {**ended.summary(), "connected": False} if ended is not None else None

    def start_viewer(self) -> None:
        if self.settings.viewer and self.viewer is None:
            from app.auth import is_loopback
            from app.viewer import Viewer

            # viser has no authentication: it listens on loopback only, and the app serves it under /viewer/
            # behind the keys (app.api.viewer_proxy). SEMMAP_VIEWER_HOST exposes its own port anyway.
            host = self.settings.viewer_bind_host()
            if not is_loopback(host):
                log.warning("the 3D view's own port %s:%d has no authentication (SEMMAP_VIEWER_HOST)", host,
                            self.settings.viewer_port)  # fmt: skip
            self.viewer = Viewer(self, host, self.settings.viewer_port)

    def close(self) -> None:
        if self.viewer is not None:
            self.viewer.close()
            self.viewer = None
        for stream in list(self._streams.values()):
            stream.close(drain=False, timeout=5.0)
        self.evidence.close()
        with self._maps_lock:
            workers = list(self._maps.values())
        for w in workers:
            try:
                w.flush_all()
            except LeaseLost:
                log.info("map %d: not saved at shutdown, another replica owns it now", w.map_id)
            except Exception:
                log.exception("map %d: could not save landmarks at shutdown", w.map_id)
        if self.relay is not None:
            self.relay.close()
        self.leases.close()
        self.engine.dispose()
        if self._sqlite_lock is not None:
            self._sqlite_lock.close()
            self._sqlite_lock = None


def registrar_config(settings: Settings, tuned: Mapping[str, tuple[int, int]] | None = None) -> RegistrarConfig | None:
    """The registrar settings SEMMAP_REGISTRAR_CONFIRM / SEMMAP_REGISTRAR_GATE_M ask for; without a rule, the
    server detector's ``tuned`` per-class rules (its model's semmap_confirm); None: the defaults."""
    if settings.registrar_confirm:
        return uniform_config(parse_confirm_rule(settings.registrar_confirm), settings.registrar_gate_m)
    return uniform_config(None, settings.registrar_gate_m, per_class_confirm(tuned or {}))


def load_detector(settings: Settings) -> ServerDetector | None:
    """None for edge inference; otherwise the ONNX detector the settings name."""
    if settings.detector in ("", "edge"):
        return None
    from app.detector import load
    from engine.detect.slicing import Slicing

    return load(
        settings.detector,
        settings.detector_threads,
        settings.detector_conf,
        settings.detector_spin,
        Slicing.parse(settings.detector_slices),
    )
