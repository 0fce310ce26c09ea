"""The service owns its robot streams and their counters (in-process Service, real SQLite, no server)."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import pytest

from app.db.models import MapRow, SessionRow
from app.protocol import Ack, AckStatus, ErrorMsg, Hello, Reply, encode_depth_blob, frame_message, hello_message
from app.service import Service, event_json
from app.settings import Settings
from engine.camera import CameraIntrinsics
from engine.footprint import Footprint
from engine.registration import EventKind, Landmark, LandmarkEvent, LandmarkState

K = CameraIntrinsics.from_fov(64, 48, math.radians(60))


def _service(tmp_path: Path) -> tuple[Service, int]:
    svc = Service(Settings(database_url=f"sqlite:///{tmp_path / 'semmap.db'}", viewer=False))
    with svc.sessions.begin() as db:
        row = MapRow(name="floor", description="")
        db.add(row)
        db.flush()
        map_id = row.id
    return svc, map_id


def _hello() -> Hello:
    return Hello.from_json(hello_message("floor", K, np.eye(4)))


def _frame(seq: int) -> dict[str, object]:
    depth = encode_depth_blob(np.full((48, 64), 2000, np.uint16), "raw")
    return frame_message(seq, 1_000 + seq, depth, T_map_camera=np.eye(4), detections=[])


def _wait_for(replies: list[Reply], n: int) -> None:
    deadline = time.monotonic() + 30
    while sum(isinstance(r, Ack) for r in replies) < n:
        assert time.monotonic() < deadline, replies
        time.sleep(0.01)


def _metric_lines(svc: Service) -> list[str]:
    text = svc.metrics.render().decode()
    return sorted(line for line in text.splitlines() if line.startswith(("semmap_frames_total", "semmap_robots")))


def test_a_stream_is_registered_and_unregistered_by_the_service_alone(tmp_path: Path) -> None:
    svc, map_id = _service(tmp_path)
    try:
        replies: list[Reply] = []
        stream, welcome = svc.attach_stream("r1", map_id, _hello(), replies.append)
        assert welcome.session_id == stream.session_id and welcome.map_id == map_id
        assert (welcome.last_seq, welcome.resumed, welcome.detector) == (-1, False, "edge")
        assert svc.streams == {"r1": stream}
        with pytest.raises(TypeError):
            svc.streams["r2"] = stream  # type: ignore[index]
        assert svc.robot_stats("r1")["connected"] is True  # type: ignore[index]
        svc.detach_stream(stream)
        assert dict(svc.streams) == {} and set(svc.last_stats) == {"r1"}
        stats = svc.robot_stats("r1")
        assert stats is not None and stats["connected"] is False and stats["session_id"] == welcome.session_id
    finally:
        svc.close()


def test_a_reconnect_replaces_the_stream_and_the_old_connections_end_leaves_it(tmp_path: Path) -> None:
    svc, map_id = _service(tmp_path)
    try:
        old, first = svc.attach_stream("r1", map_id, _hello(), lambda _: None)
        new, second = svc.attach_stream("r1", map_id, Hello.from_json(
            {**hello_message("floor", K, np.eye(4)), "session_id": first.session_id}), lambda _: None)  # fmt: skip
        assert second.resumed and second.session_id == first.session_id
        svc.detach_stream(old)  # the old connection notices it is gone only now
        assert svc.streams == {"r1": new}
        svc.detach_stream(new, end_session=True)
        assert dict(svc.streams) == {}
    finally:
        svc.close()


def test_frame_counters_are_the_streams_and_metrics_export_them(tmp_path: Path) -> None:
    svc, map_id = _service(tmp_path)
    try:
        replies: list[Reply] = []
        stream, _ = svc.attach_stream("r1", map_id, _hello(), replies.append)
        assert _metric_lines(svc) == ["semmap_robots_connected 1.0"]
        for seq in range(3):
            assert stream.receive(_frame(seq), time.perf_counter()) is None
        _wait_for(replies, 3)
        duplicate = stream.receive(_frame(1), time.perf_counter())
        assert duplicate == Ack(1, AckStatus.DUPLICATE, "seq <= 2")
        bad = {**_frame(3), "stamp_ns": -1}
        assert stream.receive(bad, time.perf_counter()) is None
        _wait_for(replies, 4)
        assert [r.status for r in replies if isinstance(r, Ack)] == ["accepted"] * 3 + ["rejected"]
        assert [(r.code, r.seq) for r in replies if isinstance(r, ErrorMsg)] == [("bad_frame", 3)]
        st = stream.stats
        assert (st.received, st.processed, st.rejected, st.duplicates) == (4, 3, 1, 1)
        expected = [
            'semmap_frames_total{robot="r1",status="processed"} 3.0',
            'semmap_frames_total{robot="r1",status="rejected"} 1.0',
        ]
        assert _metric_lines(svc) == [*expected, "semmap_robots_connected 1.0"]
        svc.detach_stream(stream)
        # A disconnected robot's counters stay as they ended; the session row has them too.
        assert _metric_lines(svc) == [*expected, "semmap_robots_connected 0.0"]
        stats = svc.robot_stats("r1")
        assert stats is not None and (stats["frames_processed"], stats["frames_rejected"]) == (3, 1)
        with svc.sessions() as db:
            row = db.get(SessionRow, stream.session_id)
            assert row is not None and (row.frames_received, row.frames_processed, row.frames_rejected) == (4, 3, 1)
    finally:
        svc.close()


def test_a_landmark_event_keeps_the_events_websockets_keys() -> None:
    lm = Landmark(3, "bench", LandmarkState.CONFIRMED, Footprint(1.0, 2.0, 1.2, 0.4, 0.1), 0.0, 0.5, (1.0, 2.0, 0.25),
                  0.9, 5, 0, 1, 5, 0.8, "bench")  # fmt: skip
    e = event_json(LandmarkEvent(EventKind.CREATED, lm, 5, 5, "confirmed"), 42, 7)
    assert e == {
        "kind": "created", "id": 42, "engine_id": 3, "map_id": 7, "class": "bench", "state": "confirmed",
        "reason": "confirmed", "footprint": {"cx": 1.0, "cy": 2.0, "length": 1.2, "width": 0.4, "yaw": 0.1},
        "z_min": 0.0, "z_max": 0.5, "confidence": 0.9,
    }  # fmt: skip
    assert list(e) == ["kind", "id", "engine_id", "map_id", "class", "state", "reason", "footprint", "z_min",
                       "z_max", "confidence"]  # fmt: skip
