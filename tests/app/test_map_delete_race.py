"""Deleting a map while robots say hello to it: the two are exclusive, so a frame acked ``accepted`` is
always stored, a hello to a map deleted meanwhile is refused with ``unknown_map``, a deletion while a robot
streams is a 409, and nothing is a 500."""

from __future__ import annotations

import asyncio
import random
import time
from pathlib import Path
from typing import Any

import pytest

from app.client import ClientError, RobotClient, rest, stream_frames
from tests.app.helpers import messages

pytestmark = pytest.mark.slow

ROUNDS = 40


async def _call(*args: Any) -> Any:
    return await asyncio.get_running_loop().run_in_executor(None, lambda: rest(*args))


async def _delete(http: str, map_id: int, delay: float) -> tuple[int, float]:
    await asyncio.sleep(delay)
    try:
        await _call(http, "DELETE", f"/api/v1/maps/{map_id}")
        return 204, time.monotonic()
    except ClientError as exc:
        return exc.status or 0, time.monotonic()


async def _robot(
    ws: str, robot: str, hello: dict[str, Any], frames: list[dict[str, Any]], delay: float
) -> dict[str, Any]:
    await asyncio.sleep(delay)
    try:
        async with RobotClient(ws, robot, hello) as client:
            stats = await stream_frames(client, frames, window=2, reconnect_s=5.0)
            out = {"welcome": client.welcome, "stats": stats, "streaming_until": time.monotonic()}
        return out
    except ClientError as exc:
        return {"refused": str(exc)}


def test_hellos_racing_map_deletions(server_factory: Any, db_url: str, sequence_dir: Path) -> None:
    server = server_factory(db_url).start()
    src, _hello, frames = messages(sequence_dir, 3)
    rng = random.Random(7)
    outcomes = {"refused": 0, "deleted_after": 0, "kept": 0}

    async def one(i: int) -> None:
        name = f"race-{i}"
        m = await _call(server.http, "POST", "/api/v1/maps", None, {"name": name})
        robot, (status, deleted_at) = await asyncio.gather(
            _robot(server.ws, f"racer-{i}", src.hello(name), frames, rng.uniform(0, 0.02)),
            _delete(server.http, m["id"], rng.uniform(0, 0.03)),
        )
        assert status in (204, 409), f"round {i}: DELETE answered {status}"
        if "refused" in robot:
            assert "unknown_map" in robot["refused"], f"round {i}: {robot['refused']}"
            assert status == 204
            outcomes["refused"] += 1
            return
        stats = robot["stats"]
        assert not [e for e in stats.errors if e.code != "no_tf"], f"round {i}: {stats.errors}"
        if status == 204:
            # Deleted only once the robot had stopped streaming (it said bye after its last ack).
            assert deleted_at >= robot["streaming_until"] or stats.accepted == 0, f"round {i}: deleted mid-stream"
            outcomes["deleted_after"] += 1
            return
        # The map stayed: every accepted frame is in its session, every landmark created is stored.
        session = await _call(server.http, "GET", f"/api/v1/sessions/{robot['welcome']['session_id']}")
        assert session["map_id"] == m["id"] and session["frames_processed"] == stats.accepted, f"round {i}"
        for e in stats.events:
            if e.get("kind") == "created":
                assert (await _call(server.http, "GET", f"/api/v1/landmarks/{e['id']}"))["map_id"] == m["id"]
        outcomes["kept"] += 1
        deadline = time.monotonic() + 60
        while (await _delete(server.http, m["id"], 0))[0] != 204:  # the server ends the stream after bye
            assert time.monotonic() < deadline, f"round {i}: map never deletable after its robot left"
            await asyncio.sleep(0.05)

    async def run() -> None:
        for i in range(ROUNDS):
            await one(i)

    asyncio.run(run())
    assert server.proc.poll() is None
    log = server.log()
    assert "Traceback" not in log and " 500 " not in log, log
    assert rest(server.http, "GET", "/api/v1/maps") == []
    assert outcomes["refused"] and outcomes["kept"], f"the race was not exercised: {outcomes}"
