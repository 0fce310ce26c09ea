"""Evidence per landmark: camera crops of its best observations, kept with it in the database.

A mapped frame that carries colour offers the crops of the landmarks it observed (:meth:`Evidence.offer`,
in the robot's worker thread). Only a crop that would enter the landmark's set (:func:`keep`: the best
``KEEP`` by observation weight, at most one per ``MIN_GAP_NS`` slot of stamps, so that one pause in front
of an object does not fill the set with the same picture) is cut out there: a copy of the box region and its
mask, no encoding. One writer thread draws the mask's outline, scales, encodes the JPEG and stores it,
pruning the landmark's set to what :func:`keep` keeps; its queue is bounded and a full queue drops the
crop (the next frame offers again), so the frames never wait on it.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from numpy.typing import NDArray
from sqlalchemy import delete, select
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from app.db.models import EvidenceRow, LandmarkRow

if TYPE_CHECKING:
    from engine.detections import Detections
    from engine.observation import Observation

log = logging.getLogger("semmap.evidence")

KEEP = 3
"""Crops kept per landmark."""
MAX_SIDE = 320
"""Longest side of a stored crop, pixels."""
MIN_GAP_NS = 1_000_000_000
"""A landmark keeps at most one crop per slot of this many nanoseconds of stamps (the best of it)."""
PAD = 0.2
"""The crop's margin around the detection's box, as a fraction of the box's side on each edge."""
MIN_CONTEXT = 64
"""The crop spans at least this many pixels each way (where the frame has them): a thin or distant object
is shown with what is around it."""
JPEG_QUALITY = 80
QUEUE = 32
"""Crops waiting for the writer; beyond, a new one is dropped."""
OUTLINE_BGR = (0, 255, 0)


@dataclass(frozen=True)
class Kept:
    """What ranks a crop: its weight and stamp (``key`` identifies it: a row id, or -1 for a new one)."""

    weight: float
    stamp_ns: int
    key: int = -1


def keep(items: Sequence[Kept], n: int = KEEP, gap_ns: int = MIN_GAP_NS) -> list[Kept]:
    """The crops a landmark keeps, best first: the best of each ``gap_ns`` slot of stamps (so a robot that
    stands in front of an object for a while leaves one picture of it, not ``n`` alike), then the ``n`` best
    of those (ties: the older first)."""
    best: dict[int, Kept] = {}
    for it in sorted(items, key=lambda k: (-k.weight, k.stamp_ns, k.key)):
        best.setdefault(it.stamp_ns // gap_ns, it)
    return sorted(best.values(), key=lambda k: (-k.weight, k.stamp_ns, k.key))[:n]


@dataclass
class Crop:
    """A frame's region around one instance, cut out in the robot's worker and encoded by the writer."""

    landmark_id: int
    stamp_ns: int
    robot_id: str
    score: float
    weight: float
    bgr: NDArray[np.uint8]
    mask: NDArray[np.bool_]


def cut(color: NDArray[np.uint8], mask: NDArray[np.bool_], box: Sequence[float], pad: float = PAD) -> tuple[
    NDArray[np.uint8], NDArray[np.bool_]
]:  # fmt: skip
    """The box (x0, y0, x1, y1 pixels, x1/y1 exclusive) grown by ``pad`` of its size on each side (to at
    least ``MIN_CONTEXT`` pixels each way) and clipped to the image: copies of the colour and mask there, scaled
    down to ``MAX_SIDE`` pixels on the longest side where larger."""
    h, w = color.shape[:2]
    x0, y0, x1, y1 = (float(v) for v in box)
    px, py = pad * max(x1 - x0, 1.0), pad * max(y1 - y0, 1.0)
    px = max(px, (MIN_CONTEXT - (x1 - x0)) / 2)
    py = max(py, (MIN_CONTEXT - (y1 - y0)) / 2)
    a, b = max(0, int(x0 - px)), max(0, int(y0 - py))
    c, d = min(w, int(np.ceil(x1 + px))), min(h, int(np.ceil(y1 + py)))
    if c <= a or d <= b:
        a, b, c, d = 0, 0, w, h
    crop, m = color[b:d, a:c], mask[b:d, a:c]
    s = MAX_SIDE / max(d - b, c - a)
    if s < 1.0:  # scaled here, so a queued crop of a large object in a large image stays small
        size = (max(1, round((c - a) * s)), max(1, round((d - b) * s)))
        return (cv2.resize(crop, size, interpolation=cv2.INTER_AREA),
                cv2.resize(m.view(np.uint8), size, interpolation=cv2.INTER_NEAREST).astype(bool))  # fmt: skip
    return crop.copy(), m.copy()


def render(bgr: NDArray[np.uint8], mask: NDArray[np.bool_], max_side: int = MAX_SIDE) -> NDArray[np.uint8]:
    """The crop scaled so its longest side is at most ``max_side`` (never enlarged), with the mask's
    outline drawn on it."""
    h, w = bgr.shape[:2]
    s = min(1.0, max_side / max(h, w))
    img = np.ascontiguousarray(bgr)
    m = mask.astype(np.uint8)
    if s < 1.0:
        size = (max(1, round(w * s)), max(1, round(h * s)))
        img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
        m = cv2.resize(m, size, interpolation=cv2.INTER_NEAREST)
    else:
        img = img.copy()
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(img, contours, -1, OUTLINE_BGR, 2 if max(img.shape[:2]) >= 120 else 1, cv2.LINE_AA)
    return img


def encode(img: NDArray[np.uint8], quality: int = JPEG_QUALITY) -> bytes:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


class Evidence:
    """The service's crop keeper: which landmarks' sets a crop would improve (a cache of each set's weights
    and stamps, read from the database on first use) and the writer thread that stores them."""

    def __init__(self, sessions: sessionmaker[Session]) -> None:
        self.sessions = sessions
        self._sets: dict[int, list[Kept]] = {}
        self._lock = threading.Lock()
        self._queue: queue.Queue[Crop | None] = queue.Queue(maxsize=QUEUE)
        self.dropped = 0
        self.written = 0
        self._thread = threading.Thread(target=self._run, name="evidence-writer", daemon=True)
        self._thread.start()

    # ----------------------------------------------------------- the robots' side
    def _set(self, landmark_id: int) -> list[Kept]:
        got = self._sets.get(landmark_id)
        if got is None:
            with self.sessions() as db:
                rows = db.execute(
                    select(EvidenceRow.weight, EvidenceRow.stamp_ns, EvidenceRow.id).where(
                        EvidenceRow.landmark_id == landmark_id
                    )
                ).all()
            got = [Kept(float(w), int(s), int(i)) for w, s, i in rows]
            if len(self._sets) > 100_000:
                self._sets.clear()
            self._sets[landmark_id] = got
        return got

    def wants(self, landmark_id: int, weight: float, stamp_ns: int) -> bool:
        """Whether a crop of this weight and stamp would enter the landmark's set; if so, it is counted in
        (so the next frames compare against it)."""
        with self._lock:
            current = self._set(landmark_id)
            new = Kept(weight, stamp_ns)
            kept = keep([*current, new])
            if new not in kept:
                return False
            self._sets[landmark_id] = kept
            return True

    def forget(self, landmark_id: int) -> None:
        with self._lock:
            self._sets.pop(landmark_id, None)

    def offer(
        self,
        color: NDArray[np.uint8] | None,
        det: Detections,
        observations: Sequence[Observation],
        sightings: dict[int, int],
        db_ids: dict[int, int],
        stamp_ns: int,
        robot_id: str,
    ) -> int:
        """A mapped frame's crops: for each confirmed landmark seen in it (``sightings``: engine id ->
        observation index; ``db_ids``: engine id -> database id) whose set the crop would improve. Returns
        how many were queued."""
        if color is None or not sightings:
            return 0
        n = 0
        for engine_id, i in sightings.items():
            db_id = db_ids.get(engine_id)
            if db_id is None or not 0 <= i < len(observations):
                continue
            obs = observations[i]
            k = obs.detection_index
            if not 0 <= k < len(det) or det.masks.shape[1:] != color.shape[:2]:
                continue
            if not self.wants(db_id, float(obs.weight), stamp_ns):
                continue
            bgr, mask = cut(color, det.masks[k], det.xyxy[k])
            crop = Crop(db_id, stamp_ns, robot_id, float(obs.score), float(obs.weight), bgr, mask)
            try:
                self._queue.put_nowait(crop)
                n += 1
            except queue.Full:
                self.dropped += 1
                self.forget(db_id)  # read again from the database next time
        return n

    # ----------------------------------------------------------- the writer
    def _run(self) -> None:
        while True:
            crop = self._queue.get()
            try:
                if crop is None:
                    return
                self._store(crop)
            except Exception:
                log.exception("landmark %s: evidence crop not stored", getattr(crop, "landmark_id", "?"))
                if crop is not None:
                    self.forget(crop.landmark_id)
            finally:
                self._queue.task_done()

    def _store(self, crop: Crop) -> None:
        img = render(crop.bgr, crop.mask)
        jpeg = encode(img)
        try:
            with self.sessions.begin() as db:
                # The landmark's row is locked until this commit: a deletion (which takes the landmark's crops
                # with it, in its own transaction) waits for it, or went first and is seen here.
                state = db.scalar(
                    select(LandmarkRow.state).where(LandmarkRow.id == crop.landmark_id).with_for_update(read=True)
                )
                if state is None or state == "deleted":
                    self.forget(crop.landmark_id)
                    return
                row = EvidenceRow(
                    landmark_id=crop.landmark_id,
                    stamp_ns=int(crop.stamp_ns),
                    robot_id=crop.robot_id[:64],
                    score=crop.score,
                    weight=crop.weight,
                    width=int(img.shape[1]),
                    height=int(img.shape[0]),
                    jpeg=jpeg,
                )
                db.add(row)
                db.flush()
                rows = db.execute(
                    select(EvidenceRow.weight, EvidenceRow.stamp_ns, EvidenceRow.id).where(
                        EvidenceRow.landmark_id == crop.landmark_id
                    )
                ).all()
                kept = keep([Kept(float(w), int(s), int(i)) for w, s, i in rows])
                ids = {k.key for k in kept}
                gone = [int(i) for _w, _s, i in rows if int(i) not in ids]
                if gone:
                    db.execute(delete(EvidenceRow).where(EvidenceRow.id.in_(gone)))
        except SQLAlchemyError:  # the landmark (or its map) deleted meanwhile, or the database is away
            log.warning("landmark %d: evidence crop not stored", crop.landmark_id, exc_info=True)
            self.forget(crop.landmark_id)
            return
        self.written += 1
        with self._lock:
            self._sets[crop.landmark_id] = kept

    def drain(self, timeout: float = 10.0) -> None:
        """Wait until the queued crops are stored (tests, shutdown)."""
        done = threading.Event()

        def waiter() -> None:
            self._queue.join()
            done.set()

        threading.Thread(target=waiter, daemon=True).start()
        done.wait(timeout)

    def close(self, timeout: float = 5.0) -> None:
        with contextlib.suppress(queue.Full):
            self._queue.put(None, timeout=timeout)
        self._thread.join(timeout)

    def stats(self) -> dict[str, Any]:
        return {"written": self.written, "dropped": self.dropped, "queued": self._queue.qsize()}
