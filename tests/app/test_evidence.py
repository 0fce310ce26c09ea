"""Evidence per landmark: camera crops of its best observations, kept with it (a real server, a real
database, a simulated robot streaming colour frames)."""

from __future__ import annotations

import asyncio
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from sqlalchemy import create_engine, func, select

from app.client import ClientError, RobotClient, rest, stream_frames
from app.db.models import EvidenceRow
from app.evidence import KEEP, MAX_SIDE, MIN_CONTEXT, MIN_GAP_NS, Kept, cut, encode, keep, render
from app.simrobot import ensure_map, frame_messages, recorded_source
from tests.app.helpers import messages, stream, wait_until

JPEG = b"\xff\xd8"


# ------------------------------------------------------------------ the pieces
def test_keep_takes_the_best_of_each_second() -> None:
    s = MIN_GAP_NS
    items = [Kept(0.9, 0, 1), Kept(0.95, s // 2, 2), Kept(0.5, 3 * s, 3), Kept(0.7, 6 * s, 4), Kept(0.6, 9 * s, 5)]
    # 0.95 wins over 0.9 half a second before it; then the best of the other seconds.
    assert [k.key for k in keep(items)] == [2, 4, 5]
    # Rising weights over a slow pass (one frame each 0.1 s): one crop per second, the last ones best.
    rising = [Kept(0.1 + 0.01 * i, i * s // 10, i) for i in range(30)]
    assert [k.key for k in keep(rising)] == [29, 19, 9]
    assert len(keep([Kept(1.0, i * s, i) for i in range(10)])) == KEEP
    assert keep([]) == []


def test_crop_is_bounded_and_outlined() -> None:
    rng = np.random.default_rng(0)
    color = rng.integers(0, 60, (960, 1280, 3), dtype=np.uint8)  # dark noise: no green of its own
    mask = np.zeros((960, 1280), bool)
    mask[100:900, 200:1100] = True
    bgr, m = cut(color, mask, (200, 100, 1100, 900))
    # the box and a margin (1260 x 960 px), scaled down when cut so a queued crop stays small
    assert bgr.shape[:2] == m.shape == (round(960 * MAX_SIDE / 1260), MAX_SIDE)
    img = render(bgr, m)
    assert max(img.shape[:2]) == MAX_SIDE
    green = (img[:, :, 1] > 150) & (img[:, :, 2] < 100)
    assert green.sum() > 500, "the mask's outline is drawn"
    data = encode(img)
    assert data[:2] == JPEG and len(data) < 100_000
    small = render(*cut(color[:50, :60], mask[:50, :60], (0, 0, 60, 50)))
    assert small.shape[:2] == (50, 60)  # never enlarged
    # A thin, distant object comes with what is around it.
    thin, _ = cut(color, mask, (600, 400, 604, 420))
    assert thin.shape[:2] == (MIN_CONTEXT, MIN_CONTEXT)
    # A box outside the image (bad detector output) gives the whole frame, never an empty picture.
    whole, _ = cut(color, mask, (5000, 5000, 6000, 6000))
    assert whole.shape == (MAX_SIDE * 3 // 4, MAX_SIDE, 3)  # the whole 4:3 frame, scaled


# ------------------------------------------------------------------ the service
def _get(url: str, key: str | None = None) -> tuple[int, str, bytes]:
    req = urllib.request.Request(url, headers={"Authorization": f"Bearer {key}"} if key else {})
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return r.status, r.headers.get("content-type", ""), r.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.headers.get("content-type", ""), exc.read()


def _evidence_rows(db_url: str) -> int:
    engine = create_engine(db_url)
    try:
        with engine.connect() as conn:
            return int(conn.execute(select(func.count()).select_from(EvidenceRow)).scalar() or 0)
    finally:
        engine.dispose()


@pytest.mark.slow
def test_streamed_landmarks_get_bounded_crops_that_go_with_them(
    db_url: str, server_factory: Any, sequence_dir: Path
) -> None:
    server = server_factory(db_url).start()
    src, hello, frames = messages(sequence_dir)
    stats = stream(server.ws, src, hello, frames)
    assert stats.accepted == len(frames)
    name = src.map_name
    landmarks = rest(server.http, "GET", f"/api/v1/maps/{name}/landmarks")
    assert len(landmarks) >= 2

    def crops() -> dict[int, list[dict[str, Any]]]:
        got = {lm["id"]: rest(server.http, "GET", f"/api/v1/landmarks/{lm['id']}/evidence") for lm in landmarks}
        return got if all(got.values()) else {}

    by_landmark = wait_until("a crop for every confirmed landmark", crops)
    sizes = []
    for lid, items in by_landmark.items():
        assert 1 <= len(items) <= KEEP
        weights = [c["weight"] for c in items]
        assert weights == sorted(weights, reverse=True), "best first"
        slots = [c["stamp_ns"] // MIN_GAP_NS for c in items]
        assert len(set(slots)) == len(slots), "one crop per second of stamps"
        for c in items:
            assert c["robot_id"] == "r1" and 0 < c["score"] <= 1 and c["url"].endswith(f"/evidence/{c['n']}.jpg")
            status, ctype, body = _get(server.http + c["url"])
            assert status == 200 and ctype == "image/jpeg" and body[:2] == JPEG
            img = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR)
            assert img is not None and img.shape[:2] == (c["height"], c["width"])
            assert max(img.shape[:2]) <= MAX_SIDE and len(body) < 60_000
            sizes.append(len(body))
        assert lid in {lm["id"] for lm in landmarks}
    print(f"crops: {len(sizes)} for {len(by_landmark)} landmarks, {min(sizes)}..{max(sizes)} bytes")
    assert len(sizes) > len(by_landmark), "a landmark seen for seconds keeps more than one crop"
    # A crop is served only under its own landmark.
    a, b = list(by_landmark)[:2]
    n_b = by_landmark[b][0]["n"]
    assert _get(f"{server.http}/api/v1/landmarks/{a}/evidence/{n_b}.jpg")[0] == 404

    # Deleted with the landmark (a false positive's pictures are gone, the rest stay).
    gone = landmarks[0]["id"]
    url = by_landmark[gone][0]["url"]
    rest(server.http, "DELETE", f"/api/v1/landmarks/{gone}")
    assert rest(server.http, "GET", f"/api/v1/landmarks/{gone}/evidence") == []
    assert _get(server.http + url)[0] == 404
    left = sum(len(v) for k, v in by_landmark.items() if k != gone)
    assert _evidence_rows(db_url) == left

    # ... and with the map.
    with pytest.raises(ClientError):
        rest(server.http, "GET", "/api/v1/landmarks/999999/evidence")
    rest(server.http, "DELETE", f"/api/v1/maps/{name}")
    assert _evidence_rows(db_url) == 0


@pytest.mark.slow
def test_crops_are_read_with_the_landmark_keys(server_factory: Any, tmp_path: Path, sequence_dir: Path) -> None:
    server = server_factory(f"sqlite:///{tmp_path / 'semmap.db'}").start()
    admin = rest(server.http, "POST", "/api/v1/keys", body={"name": "admin", "role": "admin"})["key"]
    src, hello, frames = messages(sequence_dir, 100)
    m = ensure_map(server.ws, src, admin)
    robot = rest(
        server.http, "POST", "/api/v1/keys", admin, {"name": "r", "role": "robot", "robot_id": "r1", "map_id": m["id"]}
    )["key"]
    operator = rest(server.http, "POST", "/api/v1/keys", admin, {"name": "op", "role": "operator"})["key"]
    stats = _stream(server.ws, hello, frames, robot)
    assert stats.accepted == len(frames)
    landmarks = rest(server.http, "GET", f"/api/v1/maps/{src.map_name}/landmarks", operator)

    def first() -> tuple[int, str] | None:
        for lm in landmarks:
            items = rest(server.http, "GET", f"/api/v1/landmarks/{lm['id']}/evidence", operator)
            if items:
                return lm["id"], items[0]["url"]
        return None

    lid, url = wait_until("a crop", first)
    assert _get(server.http + url, operator)[0] == 200
    for path in (f"/api/v1/landmarks/{lid}/evidence", url):
        assert _get(server.http + path, robot)[0] == 403, "a robot key reads no map data"
        assert _get(server.http + path)[0] == 401
    db = f"sqlite:///{tmp_path / 'semmap.db'}"
    rest(server.http, "DELETE", f"/api/v1/maps/{src.map_name}", admin)
    assert _evidence_rows(db) == 0

    # Frames without colour: they map as before, and no crop is made.
    m = ensure_map(server.ws, src, admin)
    robot = rest(
        server.http, "POST", "/api/v1/keys", admin, {"name": "r2", "role": "robot", "robot_id": "r1", "map_id": m["id"]}
    )["key"]
    stats = _stream(server.ws, hello, list(frame_messages(recorded_source(sequence_dir, 100), color=False)), robot)
    assert stats.accepted == 100
    assert rest(server.http, "GET", f"/api/v1/maps/{src.map_name}/landmarks", admin)
    assert _evidence_rows(db) == 0


def _stream(url: str, hello: dict[str, Any], frames: list[dict[str, Any]], key: str) -> Any:
    async def go() -> Any:
        async with RobotClient(url, "r1", hello, key) as client:
            return await stream_frames(client, frames, window=4)

    return asyncio.run(go())


def test_a_crop_never_outlives_a_landmark_deleted_meanwhile(pg_url: str) -> None:
    """The writer stores a crop while an operator's deletion of its landmark is still uncommitted: the crop's
    transaction waits for the deletion and then sees it, so no picture is left of a deleted landmark."""
    import threading

    import numpy as np
    from sqlalchemy import func, select, text

    from app.db.core import make_engine, prepare, session_factory
    from app.db.models import EvidenceRow, LandmarkRow, MapRow
    from app.db.store import EventWrite, delete_evidence, persist_events
    from app.evidence import Crop, Evidence
    from engine.footprint import Footprint
    from engine.registration import Registrar
    from engine.registration.landmark import Landmark, LandmarkState

    engine = make_engine(pg_url)
    prepare(engine)
    sessions = session_factory(engine)
    reg = Registrar()
    reg.seed([Landmark(1, "rubbish_bin", LandmarkState.CONFIRMED, Footprint(1, 1, 0.4, 0.4, 0), 0, 0.8,
                       (1, 1, 0.4), 0.9, 10, 0, 1, 2, 0.8)])  # fmt: skip
    with sessions.begin() as db:
        m = MapRow(name="floor")
        db.add(m)
        db.flush()
        rows = persist_events(db, m.id, None, [EventWrite("created", lm, "imported", 0, reg.landmark_record(lm.id))
                                              for lm in reg.landmarks()])  # fmt: skip
        db.flush()
        lid = rows[1].id
    evidence = Evidence(sessions)
    crop = Crop(lid, 1, "r1", 0.9, 0.9, np.full((40, 40, 3), 128, np.uint8), np.ones((40, 40), bool))
    try:
        deleting = sessions()
        deleting.begin()
        row = deleting.get(LandmarkRow, lid)
        assert row is not None
        row.state = "deleted"
        delete_evidence(deleting, lid)
        deleting.flush()  # the landmark's row is now locked by the uncommitted deletion
        failures: list[BaseException] = []

        def store() -> None:
            try:
                evidence._store(crop)
            except BaseException as exc:  # reported by the test below
                failures.append(exc)

        storing = threading.Thread(target=store)
        storing.start()
        deadline = time.monotonic() + 60
        with engine.connect() as c:  # wait until the crop's transaction waits on the deletion's lock
            while time.monotonic() < deadline:
                waiting = c.execute(
                    text(
                        "SELECT count(*) FROM pg_stat_activity "
                        "WHERE wait_event_type = 'Lock' AND datname = current_database()"
                    )
                ).scalar()
                c.rollback()  # pg_stat_activity is read once per transaction
                if waiting or not storing.is_alive():
                    break
                time.sleep(0.02)
        assert waiting, "the crop's transaction never waited on the deletion's lock"
        deleting.commit()
        deleting.close()
        storing.join(60)
        assert not storing.is_alive() and not failures, failures
        with sessions() as db:
            assert db.scalar(select(func.count()).select_from(EvidenceRow).where(EvidenceRow.landmark_id == lid)) == 0
    finally:
        evidence.close()
        engine.dispose()
