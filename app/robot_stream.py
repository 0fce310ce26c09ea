"""One connected robot's stream (:class:`RobotStream`): where a robot's frame becomes landmarks. It holds the
robot's frame queue, TF buffer and counters (:class:`StreamStats`) and the worker pipeline that maps its frames.

Threads: the event loop only receives, unpacks headers and queues; each connected robot has a pipeline
of worker threads in two stages. The first (``Settings.detect_workers`` threads) decodes frames, looks up
their poses and runs the detector, several frames at once (onnxruntime and the image codecs release the
GIL); the second (one thread) takes them in frame order, registers each (holding the map's lock, so
several robots can map one floor), writes the database and hands the ack back to the loop. While frame
k is registered, frames k+1 and k+2 are detected: both cores for one robot. Frames and their acks keep
their order.
"""

from __future__ import annotations

import contextlib
import importlib.util
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

import numpy as np
from sqlalchemy import case, update
from sqlalchemy.orm import Session

from app.db.models import MapRow, SessionRow
from app.leases import Lease, LeaseLost
from app.protocol import (
    LEASE_LOST,
    Ack,
    Close,
    ErrorMsg,
    Frame,
    Hello,
    IncomingFrame,
    ProtocolError,
    Reply,
    TFEdge,
    frame_seq,
    parse_tf_edges,
)
from app.recorder import Recorder, recording_on, wanted
from app.settings import default_record_dir
from engine.detections import Detections
from engine.errors import ExtrapolationError, InputError, SemmapError, TransformLookupError
from engine.pipeline import map_frame
from engine.registration import Landmark
from engine.tf import TransformBuffer

if TYPE_CHECKING:
    from app.service import MapWorker, Service

log = logging.getLogger("semmap.service")

TF_WAIT_S = 0.25
"""How long a frame waits for TF to reach its stamp before it is rejected."""


@dataclass
class StreamStats:
    """A robot's counters and timings: the one place its frames are counted. The session row keeps the
    frame counters across reconnects and restarts (written with each processed or rejected frame, read
    back when the session is resumed), and ``/metrics`` exports them (:meth:`Service.frame_counts`)."""

    received: int = 0
    processed: int = 0
    dropped: int = 0
    rejected: int = 0
    duplicates: int = 0
    detections: int = 0
    observations: int = 0
    landmark_events: int = 0
    latency_ms: deque[float] = field(default_factory=lambda: deque(maxlen=2000))
    stage_ms: dict[str, deque[float]] = field(default_factory=dict)
    processed_at: deque[float] = field(default_factory=lambda: deque(maxlen=300))
    connected_at: float = field(default_factory=time.time)
    last_frame_at: float | None = None
    last_pose: list[float] | None = None

    def stage(self, name: str, seconds: float) -> None:
        self.stage_ms.setdefault(name, deque(maxlen=2000)).append(seconds * 1000.0)

    def frame_counts(self) -> dict[str, int]:
        """Frames by outcome, as ``/metrics`` labels them."""
        return {"processed": self.processed, "dropped": self.dropped, "rejected": self.rejected}

    def fps(self) -> float:
        t = self.processed_at
        if len(t) < 2 or t[-1] == t[0]:
            return 0.0
        return (len(t) - 1) / (t[-1] - t[0])

    def summary(self) -> dict[str, Any]:
        lat = np.asarray(self.latency_ms) if self.latency_ms else None
        return {
            "frames_received": self.received,
            "frames_processed": self.processed,
            "frames_dropped": self.dropped,
            "frames_rejected": self.rejected,
            "frames_duplicate": self.duplicates,
            "detections": self.detections,
            "observations": self.observations,
            "landmark_events": self.landmark_events,
            "fps": round(self.fps(), 2),
            "latency_ms": {
                "p50": float(np.percentile(lat, 50)) if lat is not None else None,
                "p95": float(np.percentile(lat, 95)) if lat is not None else None,
                "p99": float(np.percentile(lat, 99)) if lat is not None else None,
            },
            "stage_ms_p50": {k: float(np.median(v)) for k, v in self.stage_ms.items() if v},
            "last_frame_at": self.last_frame_at,
            "pose": self.last_pose,
        }


@dataclass(frozen=True)
class _EndedStream:
    """A disconnected robot's last session: where it was and its counters as they ended."""

    map_id: int
    session_id: int
    stats: StreamStats

    def summary(self) -> dict[str, Any]:
        return {"map_id": self.map_id, "session_id": self.session_id, **self.stats.summary()}


class _Abandoned(Exception):
    """A queued frame given up at disconnect, neither mapped nor rejected."""


@dataclass
class _Queued:
    frame: IncomingFrame
    t_recv: float

    @property
    def seq(self) -> int:
        return self.frame.seq


@dataclass
class _Prepared:
    """A frame through the pipeline's first stage: decoded, posed and detected, or refused (``error``)."""

    item: _Queued
    frame: Frame | None = None
    T: np.ndarray | None = None
    det: Detections | None = None
    weak: Detections | None = None
    error: tuple[str, str] | None = None
    """(code, message) of a frame the first stage refused."""
    abandoned: bool = False
    """Given up at disconnect while waiting for TF: neither mapped nor rejected (the robot resends it)."""
    t_decode: float = 0.0
    t_detect: float = 0.0


PIPELINE_AHEAD = 1
"""Frames taken from a robot's queue and not yet registered, beyond one per first-stage worker (more only adds
latency and holds decoded frames in memory)."""


class RobotStream:
    """One connected robot: its bounded frame queue (latest wins), TF buffer and worker thread."""

    def __init__(
        self,
        service: Service,
        robot_id: str,
        hello: Hello,
        session: SessionRow,
        send: Callable[[Reply | Close], None],
    ) -> None:
        self.service = service
        self.robot_id = robot_id
        self.hello = hello
        self.session_id = session.id
        self.map_id = session.map_id
        self.map = service.map_worker(session.map_id)
        self.last_seq = session.last_seq
        """The highest sequence number mapped (accepted) in this session."""
        self._unfinished: set[int] = set()
        """Sequence numbers queued or being processed (guarded by ``_cond``)."""
        self._send = send
        # Counters carry on over reconnects (they are the session's).
        self.stats = StreamStats(
            received=session.frames_received,
            processed=session.frames_processed,
            dropped=session.frames_dropped,
            rejected=session.frames_rejected,
        )
        self.tf = TransformBuffer(cache_ns=30_000_000_000)
        self.tf.add(hello.base_frame, hello.camera_frame, 0, hello.T_base_camera, static=True)
        self.tf_lock = threading.Lock()
        self._queue: deque[_Queued] = deque()
        # The pipeline: a frame taken from the queue gets the next ticket; the first stage files it under its
        # ticket when done, the second takes tickets in order.
        self._tickets = 0
        self._next = 0
        self._ready: dict[int, _Prepared] = {}
        self._workers = max(1, service.settings.detect_workers)
        self._workers_left = self._workers
        self._discard = False
        self._cond = threading.Condition()
        self._stop = False
        self._prep_threads = [
            threading.Thread(target=self._prepare_loop, name=f"robot-{robot_id}-detect-{k}", daemon=True)
            for k in range(self._workers)
        ]
        self.recorder = self._recorder(session)
        self._thread = threading.Thread(target=self._run, name=f"robot-{robot_id}", daemon=True)
        for t in self._prep_threads:
            t.start()
        self._thread.start()

    def _recorder(self, session: SessionRow) -> Recorder | None:
        """A recording of this session's mapped frames, where ``SEMMAP_RECORD`` asks for one (app/recorder.py)."""
        cfg = self.service.settings
        if not recording_on(cfg.record):  # before the map's name is looked up
            return None
        with self.service.sessions() as db:
            m = db.get(MapRow, session.map_id)
            name = m.name if m is not None else str(session.map_id)
        if not wanted(cfg.record, name, self.robot_id):
            return None
        if importlib.util.find_spec("rosbags") is None:
            log.error("SEMMAP_RECORD is set, but recordings need rosbags: pip install 'semmap[ros]'; not recording")
            return None
        h = self.hello
        try:
            return Recorder(
                Path(cfg.record_dir) if cfg.record_dir else default_record_dir(),
                name,
                self.robot_id,
                session.id,
                h.intrinsics.to_camera_info(),
                h.T_base_camera,
                (h.fixed_frame, h.base_frame, h.camera_frame),
                int(cfg.record_max_mb * 1e6),
                cfg.record_chunk_frames,
            )
        except OSError:  # mapping goes on without the recording
            log.exception("robot %s: cannot record to %s", self.robot_id, cfg.record_dir or default_record_dir())
            return None

    # ----------------------------------------------------------- event-loop side
    def add_tf(self, edges: list[TFEdge], seq: int | None = None) -> None:
        """Add a message's TF edges, all or none: an edge the buffer refuses (a second parent, a cycle)
        is a ProtocolError for that message and changes nothing."""
        try:
            with self.tf_lock:
                self.tf.add_all((e.parent, e.child, e.stamp_ns, e.T) for e in edges)
        except InputError as exc:
            raise ProtocolError("bad_tf", f"tf: {exc}", seq) from exc

    def duplicate(self, seq: int) -> str | None:
        """Why a frame with this sequence number is not taken (already mapped, or not newer than a
        frame still queued), or None. Frames rejected or dropped earlier do not count."""
        if seq <= self.last_seq:
            return f"seq <= {self.last_seq}"
        with self._cond:
            newest = max(self._unfinished, default=-1)
        if seq <= newest:
            return f"seq <= {newest} (queued)"
        return None

    def receive(self, msg: Mapping[str, Any], t_recv: float) -> Ack | None:
        """A ``frame`` message on receipt: its sequence number and TF are checked (a ProtocolError for the
        frame), a duplicate is counted and answered at once (the ack returned), any other frame has its TF
        added and is queued (None: its ack comes from the worker). TF comes first, on receipt: a frame
        dropped from the queue must not take its TF with it."""
        seq = frame_seq(msg)
        why = self.duplicate(seq)
        if why is not None:
            self.stats.duplicates += 1
            return Ack.duplicate(seq, why)
        frame = IncomingFrame(seq, parse_tf_edges(msg.get("tf"), seq), msg)
        self.add_tf(frame.tf, seq)
        self.submit(frame, t_recv)
        return None

    def close_connection(self, close: Close) -> None:
        """Close the robot's connection (the map moved to another replica): frames not yet mapped are passed
        over unacked, for the robot to send again where it reconnects."""
        with self._cond:
            self._discard = True
            self._cond.notify_all()
        self._send(close)

    def refused(self, seq: int) -> None:
        """Count a frame refused on receipt (before it was queued)."""
        self.stats.rejected += 1

    def submit(self, frame: IncomingFrame, t_recv: float) -> None:
        """Queue a frame (its TF already added); a full queue drops its oldest frame (acked as dropped)."""
        self.stats.received += 1
        dropped = None
        with self._cond:
            if len(self._queue) >= self.service.settings.queue_frames:
                dropped = self._queue.popleft()
                self._unfinished.discard(dropped.seq)
            self._queue.append(_Queued(frame, t_recv))
            self._unfinished.add(frame.seq)
            self._cond.notify_all()  # the first-stage workers and the second stage share the condition
        if dropped is not None:
            self.stats.dropped += 1
            self._send(Ack.dropped(dropped.seq))

    @property
    def queued(self) -> int:
        return len(self._queue)

    def close(self, drain: bool = True, timeout: float = 30.0) -> None:
        """Stop the workers; ``drain`` first processes what is queued (acks go nowhere)."""
        with self._cond:
            if not drain:
                self._unfinished.difference_update(item.seq for item in self._queue)
                self._queue.clear()
                self._discard = True  # frames already taken are passed over, not processed
            self._stop = True
            self._cond.notify_all()
        deadline = time.monotonic() + timeout
        for t in [*self._prep_threads, self._thread]:
            t.join(max(0.0, deadline - time.monotonic()))
        if self.recorder is not None:
            self.recorder.close(max(1.0, deadline - time.monotonic()))

    # ----------------------------------------------------------- worker side
    def _prepare_loop(self) -> None:
        """A first-stage worker: the next queued frame -> decoded, posed and detected, filed under its ticket."""
        try:
            while True:
                with self._cond:
                    # Back-pressure before a frame leaves the queue: while the pipeline is full, new frames stay
                    # where a full queue can drop them (latest wins).
                    while not (self._stop and not self._queue) and (
                        not self._queue or self._tickets - self._next >= PIPELINE_AHEAD + self._workers
                    ):
                        self._cond.wait()
                    if not self._queue:
                        return
                    item = self._queue.popleft()
                    ticket = self._tickets
                    self._tickets += 1
                prepared = _Prepared(item, error=("internal_error", "the server failed on this frame"))
                try:
                    prepared = self._prepare(item)
                except _Abandoned:
                    prepared = _Prepared(item, abandoned=True)
                except Exception as exc:  # never let one frame kill the robot's worker
                    log.exception("robot %s frame %d: unexpected error", self.robot_id, item.seq)
                    prepared = _Prepared(item, error=("internal_error", f"the server failed on this frame: {exc!r}"))
                finally:  # every ticket is filed, whatever escapes, or the second stage would wait for it forever
                    with self._cond:
                        self._ready[ticket] = prepared
                        self._cond.notify_all()
        finally:
            with self._cond:
                self._workers_left -= 1
                self._cond.notify_all()

    def _run(self) -> None:
        """The second stage: prepared frames, in ticket (= frame) order -> registered, stored, acked."""
        while True:
            with self._cond:
                while self._next not in self._ready and not (self._workers_left == 0 and self._next >= self._tickets):
                    self._cond.wait()
                if self._next not in self._ready:
                    return
                prepared = self._ready.pop(self._next)
                self._next += 1
                discard = self._discard
                self._cond.notify_all()
            item = prepared.item
            if prepared.abandoned or discard:
                with self._cond:
                    self._unfinished.discard(item.seq)
                continue  # left unhandled: the robot resends it after reconnecting
            try:
                ack = self._process(prepared)
            except _Abandoned:
                continue  # not mapped and not acked: the robot sends it again where it reconnects
            except Exception as exc:  # never let one frame kill the robot's worker
                log.exception("robot %s frame %d: unexpected error", self.robot_id, item.seq)
                ack = self._reject(item, "internal_error", f"the server failed on this frame: {exc!r}")
            finally:
                with self._cond:
                    self._unfinished.discard(item.seq)
            latency_ms = round((time.perf_counter() - item.t_recv) * 1000.0, 3)
            self.stats.latency_ms.append(latency_ms)
            self.service.metrics.latency.observe(latency_ms / 1000.0)
            self._send(ack.timed(latency_ms))

    def _lease_held(self, worker: MapWorker) -> bool:
        try:
            return self.service.leases.still_held(worker.lease)
        except Exception:  # the database is away: a plain failed write
            return True

    def _moved(self, lease: Lease, item: _Queued) -> NoReturn:
        """The map's lease is gone: the frame is left unacked (the robot sends it again to the new owner) and
        the robot's connection is closed (4409)."""
        log.warning("robot %s frame %d: not stored, the map's lease was lost", self.robot_id, item.seq)
        self.service.lease_lost(lease)
        self.close_connection(LEASE_LOST)
        raise _Abandoned()

    def _reject(self, item: _Queued, code: str, message: str) -> Ack:
        self.stats.rejected += 1
        self._send(ErrorMsg(code, message, item.seq))
        if not self._discard:  # a stream sent away (lease lost) leaves the session to the map's new owner
            with contextlib.suppress(Exception), self.service.sessions.begin() as db:
                self._update_session(db, item.seq, rejected=True)
        return Ack.rejected(item.seq, code)

    def _pose(self, frame: Frame) -> np.ndarray:
        if frame.T_map_camera is not None:
            return frame.T_map_camera
        h = self.hello
        deadline = time.monotonic() + TF_WAIT_S
        while True:
            try:
                with self.tf_lock:
                    return self.tf.lookup(h.fixed_frame, h.camera_frame, frame.stamp_ns)
            except ExtrapolationError:
                if self._stop:
                    # The connection is gone while this frame waits for TF: do not record it as
                    # handled (that would make its resend a "duplicate").
                    raise _Abandoned() from None
                if time.monotonic() >= deadline:
                    raise
                time.sleep(0.01)

    def _prepare(self, item: _Queued) -> _Prepared:
        """Decode, pose and detect one frame (the pipeline's first stage); a refusal is returned, not sent, so
        that acks leave in frame order."""
        t0 = time.perf_counter()
        try:
            frame = item.frame.decode(self.hello, self.service.limits)
        except ProtocolError as exc:
            return _Prepared(item, error=(exc.code, str(exc)))
        t1 = time.perf_counter()
        try:
            T = self._pose(frame)
        except TransformLookupError as exc:
            return _Prepared(item, error=("no_tf", f"no pose for the image stamp {frame.stamp_ns}: {exc}"))
        t2 = time.perf_counter()
        try:
            det, weak = self._detect(frame)
        except ProtocolError as exc:
            return _Prepared(item, error=(exc.code, str(exc)))
        t3 = time.perf_counter()
        return _Prepared(item, frame, T, det, weak, t_decode=t1 - t0, t_detect=t3 - t2)

    def _process(self, prepared: _Prepared) -> Ack:
        """Register, store and publish one prepared frame (the pipeline's second stage)."""
        item = prepared.item
        if prepared.error is not None:
            return self._reject(item, *prepared.error)
        frame, T, det, weak = prepared.frame, prepared.T, prepared.det, prepared.weak
        assert frame is not None and T is not None and det is not None
        st = self.stats
        st.stage("decode", prepared.t_decode)
        st.stage("detect", prepared.t_detect)
        t2 = time.perf_counter()
        K = self.hello.intrinsics
        bus = self.service.bus
        worker = self.map
        with worker.lock:
            generation = worker.begin()
            try:
                result = map_frame(
                    worker.registrar, det, frame.depth_m, K, T, frame.stamp_ns, weak=weak, source=self.robot_id
                )
            except SemmapError as exc:
                return self._reject(item, "bad_frame", str(exc))
            try:
                tentative = worker.registrar.tentative() if bus.has_listeners else []
                sightings = dict(worker.registrar.sightings) if frame.color is not None else {}
                writes = worker.prepare_writes(result.events)
            except Exception:
                with worker.commit_lock:  # the registrar moved on without its writes: back to the database
                    worker.invalidate()
                raise
            # Taken before the registrar is let go: writes commit in registration order, and the next frame (of
            # any robot on this map) is registered while this one is stored.
            worker.commit_lock.acquire()
        failure: tuple[str, str] | None = None
        try:
            t3 = time.perf_counter()
            st.stage("register", t3 - t2)
            if worker.generation != generation:
                failure = ("database_error", "the frame could not be stored: an earlier frame's write failed")
            else:
                try:
                    with self.service.sessions.begin() as db:
                        events = worker.commit_writes(db, result.events, writes, self.session_id)
                        self._update_session(
                            db,
                            item.seq,
                            processed=1,
                            detections=len(det),
                            created=sum(e["kind"] == "created" for e in events),
                        )
                except LeaseLost as lost:
                    self._moved(lost.lease, item)
                except Exception as exc:
                    worker.invalidate()
                    if not self._lease_held(worker):  # cut off by a takeover: the new owner maps the frame
                        self._moved(worker.lease, item)
                    log.exception("robot %s frame %d: database write failed", self.robot_id, item.seq)
                    failure = ("database_error", f"the frame could not be stored: {exc.__class__.__name__}")
                else:
                    for e in events:  # in commit order
                        bus.publish({"type": "landmark", **e})
                    evidence_ids = {k: worker.db_ids[k] for k in sightings if k in worker.db_ids}
        finally:
            worker.commit_lock.release()
        if failure is not None:  # answered with the map let go: the session write must not hold the others up
            return self._reject(item, *failure)
        self.last_seq = max(self.last_seq, item.seq)
        st.processed += 1
        st.detections += len(det)
        st.observations += len(result.observations)
        st.landmark_events += len(events)
        t4 = time.perf_counter()
        st.stage("database", t4 - t3)
        st.processed_at.append(time.monotonic())
        st.last_frame_at = time.time()
        st.last_pose = [float(T[0, 3]), float(T[1, 3]), float(np.arctan2(T[1, 2], T[0, 2]))]
        m = self.service.metrics
        m.detections.inc(len(det))
        for name, dt in (
            ("decode", prepared.t_decode), ("detect", prepared.t_detect), ("register", t3 - t2), ("database", t4 - t3)
        ):  # fmt: skip
            m.stage.labels(name).observe(dt)
        if bus.has_listeners:
            self._publish_view(frame, T, [o.points_map for o in result.observations], tentative)
        bus.publish(
            {
                "type": "robot",
                "robot_id": self.robot_id,
                "map_id": self.map_id,
                "session_id": self.session_id,
                "connected": True,
                **st.summary(),
            }
            if st.processed % 10 == 1
            else {"type": "pose", "robot_id": self.robot_id, "map_id": self.map_id, "pose": st.last_pose}
        )
        if self.recorder is not None:
            self.recorder.add(frame.stamp_ns, frame.depth_m, frame.color, T)
        if evidence_ids:  # camera crops for the landmarks whose evidence they improve (encoded elsewhere)
            try:
                self.service.evidence.offer(
                    frame.color, det, result.observations, sightings, evidence_ids, frame.stamp_ns, self.robot_id
                )
            except Exception:  # evidence is optional: the frame is mapped and stored, whatever happens here
                log.exception("robot %s frame %d: camera crops not taken", self.robot_id, item.seq)
        return Ack.accepted(item.seq, det, len(result.observations), (r.reason for r in result.rejections), events)

    def _publish_view(self, frame: Frame, T: np.ndarray, points: list[np.ndarray], tentative: list[Landmark]) -> None:
        """The in-process ``view`` event of a mapped frame (for the 3D view): ``robot_id``, ``map_id``,
        ``T_map_camera`` (4x4 float64, metres), ``intrinsics``, ``color`` ((H, W, 3) uint8 BGR or None),
        ``points`` (the observations' (N, 3) float32 points, map frame) and ``tentative`` (the map's
        tentative tracks just after this frame, snapshots)."""
        self.service.bus.publish_local(
            {
                "type": "view",
                "robot_id": self.robot_id,
                "map_id": self.map_id,
                "T_map_camera": T,
                "intrinsics": self.hello.intrinsics,
                "color": frame.color,
                "points": points,
                "tentative": tentative,
            }
        )

    def _detect(self, frame: Frame) -> tuple[Detections, Detections | None]:
        """(the frame's detections, the server detector's weak ones or None)."""
        if frame.detections is not None:
            return frame.detections, None
        detector = self.service.detector
        if detector is None:
            raise ProtocolError(
                "no_detections",
                "this server runs no detector (SEMMAP_DETECTOR=edge): send detections with each frame, "
                "or start the server with SEMMAP_DETECTOR=path/to/model.onnx",
                frame.seq,
            )
        if frame.color is None:
            raise ProtocolError("no_color", "the server's detector needs frame.color (JPEG or PNG)", frame.seq)
        return detector.split(frame.color, self.service.settings.detector_weak_conf)

    def _update_session(
        self, db: Session, seq: int, processed: int = 0, detections: int = 0, created: int = 0, rejected: bool = False
    ) -> None:
        st = self.stats
        # Only a mapped frame moves the session's sequence number: a rejected one (which may carry any
        # number) must not make the robot's later frames duplicates.
        last_seq = (
            SessionRow.last_seq if rejected else case((SessionRow.last_seq < seq, seq), else_=SessionRow.last_seq)
        )
        db.execute(
            update(SessionRow)
            .where(SessionRow.id == self.session_id)
            .values(
                last_seq=last_seq,
                frames_received=st.received,
                frames_processed=st.processed + processed,
                frames_dropped=st.dropped,
                frames_rejected=st.rejected,
                detections=SessionRow.detections + detections,
                landmarks_created=SessionRow.landmarks_created + created,
            )
        )
