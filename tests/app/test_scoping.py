"""A key limited to one map learns nothing of another map: its robots, sessions and landmarks."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path
from typing import Any

import pytest

from app.client import ClientError, ClientStats, RobotClient, rest, stream_frames
from app.simrobot import ensure_map
from tests.app.helpers import messages

pytestmark = pytest.mark.slow


def _refused(url: str, method: str, path: str, key: str, body: Any = None) -> tuple[int | None, str]:
    with pytest.raises(ClientError) as info:
        rest(url, method, path, key, body)
    return info.value.status, str(info.value)


async def _stream(url: str, robot: str, hello: dict[str, Any], frames: list[dict[str, Any]], key: str) -> ClientStats:
    async with RobotClient(url, robot, hello, key) as client:
        return await stream_frames(client, frames)


def _wait_evidence(url: str, landmark_ids: list[int], key: str, timeout: float = 60.0) -> tuple[int, str]:
    """(a landmark among ``landmark_ids`` that has a crop, that crop's URL), waiting for the writer."""
    deadline = time.monotonic() + timeout
    while True:
        for lid in landmark_ids:
            crops = rest(url, "GET", f"/api/v1/landmarks/{lid}/evidence", key)
            if crops:
                return lid, str(crops[0]["url"])
        assert time.monotonic() < deadline, f"no evidence crop for any of landmarks {landmark_ids}"
        time.sleep(0.2)


def test_a_map_scoped_key_sees_nothing_of_another_map(server_factory: Any, tmp_path: Path, sequence_dir: Path) -> None:
    server = server_factory(f"sqlite:///{tmp_path / 'semmap.db'}").start()
    admin = rest(server.http, "POST", "/api/v1/keys", body={"name": "ops", "role": "admin"})["key"]
    src, _hello, frames = messages(sequence_dir)
    mine = ensure_map(server.ws, src, admin, name="ground-floor")
    theirs_map = ensure_map(server.ws, src, admin, name="first-floor")
    # r1 maps the first floor, r2 the ground floor; the scoped operator works on the ground floor.
    for robot_id, floor, floor_id in (("r1", "first-floor", theirs_map["id"]), ("r2", "ground-floor", mine["id"])):
        body = {"name": robot_id, "role": "robot", "robot_id": robot_id, "map_id": floor_id}
        key = rest(server.http, "POST", "/api/v1/keys", admin, body=body)["key"]
        stats = asyncio.run(_stream(server.ws, robot_id, src.hello(floor), frames, key))
        assert stats.accepted == len(frames)
    scoped = rest(
        server.http, "POST", "/api/v1/keys", admin, body={"name": "bob", "role": "operator", "map_id": mine["id"]}
    )["key"]

    robot = rest(server.http, "GET", "/api/v1/robots/r1", admin)
    assert robot["map_id"] != mine["id"] and robot["pose"] is not None
    status, text = _refused(server.http, "GET", "/api/v1/robots/r1", scoped)
    assert status == 404 and "pose" not in text
    assert rest(server.http, "GET", "/api/v1/robots/r2", scoped)["map_id"] == mine["id"]
    assert [r["id"] for r in rest(server.http, "GET", "/api/v1/robots", scoped)] == ["r2"]
    sessions = {s["robot_id"]: s for s in rest(server.http, "GET", "/api/v1/sessions", admin)}
    assert _refused(server.http, "GET", f"/api/v1/sessions/{sessions['r1']['id']}", scoped)[0] == 404
    assert rest(server.http, "GET", f"/api/v1/sessions/{sessions['r2']['id']}", scoped)["robot_id"] == "r2"
    assert [s["robot_id"] for s in rest(server.http, "GET", "/api/v1/sessions", scoped)] == ["r2"]

    theirs = rest(server.http, "GET", "/api/v1/maps/first-floor/landmarks", admin)
    ours = rest(server.http, "GET", "/api/v1/maps/ground-floor/landmarks", scoped)
    assert theirs and ours, "the patrol should confirm landmarks on both floors"
    assert _refused(server.http, "GET", f"/api/v1/landmarks/{theirs[0]['id']}", scoped)[0] == 403
    # Their landmarks' pictures too: the list and each JPEG (the admin sees them; the crops are written
    # behind the frames, so wait for one).
    evidence = _wait_evidence(server.http, [lm["id"] for lm in theirs], admin)
    lid = theirs[[lm["id"] for lm in theirs].index(evidence[0])]["id"]
    assert _refused(server.http, "GET", f"/api/v1/landmarks/{lid}/evidence", scoped)[0] == 403
    assert _refused(server.http, "GET", evidence[1], scoped)[0] == 403
    assert rest(server.http, "GET", evidence[1], admin)[:2] == b"\xff\xd8"
    ours_ev = _wait_evidence(server.http, [lm["id"] for lm in ours], scoped)
    assert rest(server.http, "GET", ours_ev[1], scoped)[:2] == b"\xff\xd8"
    # Merging a landmark of another map into one of ours: told only that it does not exist.
    status, text = _refused(
        server.http, "POST", f"/api/v1/landmarks/{ours[0]['id']}/merge", scoped, {"other": theirs[0]["id"]}
    )
    assert status == 404 and "different maps" not in text
    # An admin is told why.
    status, text = _refused(
        server.http, "POST", f"/api/v1/landmarks/{ours[0]['id']}/merge", admin, {"other": theirs[0]["id"]}
    )
    assert status == 400 and "different maps" in text
