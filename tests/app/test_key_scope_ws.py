"""Keys limited to a map on the websockets: the events stream shows a map-scoped key its map's robots and
events only; a robot key names its map (or says, explicitly, any map)."""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import websockets

from app.client import ClientError, RobotClient, rest, stream_frames
from tests.app.helpers import messages

pytestmark = pytest.mark.slow


def _status(url: str, path: str, key: str, body: Any) -> tuple[int | None, str]:
    with pytest.raises(ClientError) as info:
        rest(url, "POST", path, key, body)
    return info.value.status, str(info.value)


def test_robot_keys_name_their_map(server_factory: Any, tmp_path: Path) -> None:
    server = server_factory(f"sqlite:///{tmp_path / 'semmap.db'}").start()
    admin = rest(server.http, "POST", "/api/v1/keys", body={"name": "ops", "role": "admin"})["key"]
    floor = rest(server.http, "POST", "/api/v1/maps", admin, {"name": "floor-1"})
    status, text = _status(server.http, "/api/v1/keys", admin, {"name": "r", "role": "robot", "robot_id": "r"})
    assert status == 400 and "map_id" in text and "any_map" in text
    both = {"name": "r", "role": "robot", "robot_id": "r", "map_id": floor["id"], "any_map": True}
    assert _status(server.http, "/api/v1/keys", admin, both)[0] == 400
    body = {"name": "r", "role": "robot", "robot_id": "r", "map_id": floor["id"]}
    assert rest(server.http, "POST", "/api/v1/keys", admin, body)["map_id"] == floor["id"]
    anywhere = rest(server.http, "POST", "/api/v1/keys", admin, {**body, "map_id": None, "any_map": True})
    assert anywhere["map_id"] is None

    env = {**os.environ, "SEMMAP_DATABASE_URL": server.db_url}

    def cli(*args: str) -> subprocess.CompletedProcess[str]:
        cmd = [sys.executable, "-m", "app.cli", "keys", "create", "--name", "r2", "--role", "robot", "--robot", "r2"]
        return subprocess.run([*cmd, *args], env=env, capture_output=True, text=True, timeout=120)

    for args in ((), ("--map-id", "999"), ("--map-id", str(floor["id"]), "--any-map")):
        out = cli(*args)
        assert out.returncode == 2, (args, out.stderr)
        assert out.stderr.strip().startswith("semmap: error: ") and len(out.stderr.strip().splitlines()) == 1
    assert cli("--map-id", str(floor["id"])).returncode == 0
    assert cli("--any-map").returncode == 0


async def _events(url: str, key: str, into: list[dict[str, Any]], ready: asyncio.Event) -> None:
    async with websockets.connect(f"{url}/api/v1/events?api_key={key}") as ws:
        ready.set()
        async for raw in ws:
            into.append(json.loads(raw))


async def _until(what: str, check: Any, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not check():
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout:.0f} s: {what}")
        await asyncio.sleep(0.05)


def test_events_show_a_map_scoped_key_its_map_only(server_factory: Any, tmp_path: Path, sequence_dir: Path) -> None:
    server = server_factory(f"sqlite:///{tmp_path / 'semmap.db'}").start()
    admin = rest(server.http, "POST", "/api/v1/keys", body={"name": "ops", "role": "admin"})["key"]
    src, _hello, frames = messages(sequence_dir, 3)
    a = rest(server.http, "POST", "/api/v1/maps", admin, {"name": "floor-a"})
    rest(server.http, "POST", "/api/v1/maps", admin, {"name": "floor-b"})
    key_a = rest(server.http, "POST", "/api/v1/keys", admin, {"name": "ra", "role": "robot", "robot_id": "ra",
                                                              "map_id": a["id"]})["key"]  # fmt: skip
    key_b = rest(server.http, "POST", "/api/v1/keys", admin, {"name": "rb", "role": "robot", "robot_id": "rb",
                                                              "any_map": True})["key"]  # fmt: skip
    scoped = rest(server.http, "POST", "/api/v1/keys", admin, {"name": "bob", "role": "operator", "map_id": a["id"]})

    async def go() -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
        async with (
            RobotClient(server.ws, "ra", src.hello("floor-a"), key_a) as ra,
            RobotClient(server.ws, "rb", src.hello("floor-b"), key_b) as rb,
        ):
            # A robot key for floor-a may not stream to floor-b; the any-map key streams to floor-b.
            with pytest.raises(ClientError, match="forbidden_map"):
                async with RobotClient(server.ws, "ra", src.hello("floor-b"), key_a):
                    pass
            seen_scoped: list[dict[str, Any]] = []
            seen_admin: list[dict[str, Any]] = []
            ready = [asyncio.Event(), asyncio.Event()]
            tasks = [
                asyncio.create_task(_events(server.ws, scoped["key"], seen_scoped, ready[0])),
                asyncio.create_task(_events(server.ws, admin, seen_admin, ready[1])),
            ]
            await _until("both event streams said hello", lambda: seen_scoped and seen_admin)
            await stream_frames(ra, frames)
            await stream_frames(rb, frames)
            b_id = rb.welcome["map_id"]
            await _until(
                "the admin saw both robots' poses", lambda: {e.get("map_id") for e in seen_admin} >= {a["id"], b_id}
            )
            await _until(
                "the scoped key saw floor-a's robot", lambda: any(e.get("robot_id") == "ra" for e in seen_scoped)
            )
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            return seen_scoped, seen_admin

    seen_scoped, seen_admin = asyncio.run(go())
    assert seen_scoped[0] == {"type": "hello", "robots": ["ra"]}
    assert sorted(seen_admin[0]["robots"]) == ["ra", "rb"]
    assert all(e.get("map_id") == a["id"] for e in seen_scoped[1:]), seen_scoped
    assert not any("rb" in json.dumps(e) for e in seen_scoped)
