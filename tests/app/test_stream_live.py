"""Bad input over a live connection: each message gets its error and the stream goes on."""

from __future__ import annotations

import asyncio
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import websockets

from app.client import ClientError, RobotClient, rest, stream_frames
from app.protocol import Ack, AckStatus, encode_depth_blob, pack, unpack
from app.simrobot import ensure_map
from tests.app.helpers import messages

pytestmark = pytest.mark.slow


async def _recv_until(ws: Any, kind: str, seq: int | None = None, timeout: float = 30) -> dict[str, Any]:
    while True:
        msg = unpack(await asyncio.wait_for(ws.recv(), timeout))
        if msg["type"] == kind and (seq is None or msg.get("seq") == seq):
            return msg


def test_bad_messages_get_errors_and_the_stream_goes_on(
    server_factory: Any, tmp_path: Path, sequence_dir: Path
) -> None:
    server = server_factory(f"sqlite:///{tmp_path / 'db.sqlite'}").start()
    src, hello, frames = messages(sequence_dir, 12)
    ensure_map(server.ws, src)
    url = f"{server.ws}/api/v1/robots/r1/stream"

    async def go() -> None:
        async with websockets.connect(url, max_size=None, compression=None) as ws:
            await ws.send(pack(frames[0]))  # before hello
            err = await _recv_until(ws, "error")
            assert err["code"] == "hello_required"
            await ws.send(pack({**hello, "v": 99}))
            err = await _recv_until(ws, "error")
            assert err["code"] == "unsupported_version" and "speaks version 1" in err["message"]
            await ws.send(pack({**hello, "map": "no-such-floor"}))
            err = await _recv_until(ws, "error")
            assert err["code"] == "unknown_map"
            await ws.send(pack(hello))
            welcome = await _recv_until(ws, "welcome")
            assert welcome["last_seq"] == -1

            good = iter(frames)

            async def send_good() -> None:
                f = next(good)
                await ws.send(pack(f))
                ack = await _recv_until(ws, "ack", f["seq"])
                assert ack["status"] == "accepted", ack

            await send_good()
            data = pack(frames[1])
            await ws.send(data[: len(data) // 2])  # truncated msgpack
            assert (await _recv_until(ws, "error"))["code"] == "bad_msgpack"
            next(good)
            await send_good()  # frames[2]
            bad = dict(frames[3])
            bad["depth"] = encode_depth_blob(np.zeros((10, 10), np.uint16), "png16")
            await ws.send(pack(bad))
            err = await _recv_until(ws, "error", 3)
            assert err["code"] == "bad_depth" and "camera_info says 320x240" in err["message"]
            assert (await _recv_until(ws, "ack", 3))["status"] == "rejected"
            next(good)
            await send_good()  # frames[4]
            bad = dict(frames[5])
            bad["color"] = {"format": "jpeg", "data": b"\xff\xd8\xff\xe0 not a jpeg"}
            await ws.send(pack(bad))
            assert (await _recv_until(ws, "error", 5))["code"] == "bad_color"
            next(good)
            bad = dict(frames[6])
            bad.pop("tf", None)
            bad["T_map_camera"] = [math.nan] * 16
            await ws.send(pack(bad))
            assert (await _recv_until(ws, "error", 6))["code"] == "bad_pose"
            next(good)
            await send_good()  # frames[7]
            await ws.send(pack(frames[7]))  # a duplicate
            assert (await _recv_until(ws, "ack", 7))["status"] == "duplicate"
            await send_good()  # frames[8]

    asyncio.run(go())
    robot = rest(server.http, "GET", "/api/v1/robots/r1")
    assert robot["frames_processed"] == 5 and robot["frames_rejected"] == 3 and robot["frames_duplicate"] == 1


def test_oversized_message_is_refused_before_it_is_read(
    server_factory: Any, tmp_path: Path, sequence_dir: Path
) -> None:
    server = server_factory(f"sqlite:///{tmp_path / 'db.sqlite'}", SEMMAP_MAX_MESSAGE_MB="8").start()
    src, hello, frames = messages(sequence_dir, 10)
    ensure_map(server.ws, src)

    async def go() -> tuple[int | None, Any]:
        client = RobotClient(server.ws, "r1", hello)
        await client.connect()
        await stream_frames(client, frames[:4])
        huge = pack({**frames[4], "seq": 4, "junk": b"\x00" * (200 * 1024 * 1024)})
        try:
            await client.send(huge, 4)
            await asyncio.wait_for(client._receiver, 30)  # type: ignore[arg-type]
        except Exception:
            pass
        code = client.closed_code
        # The robot reconnects and its session goes on where it was.
        stats = await stream_frames(client, frames[4:], window=4)
        await client.close()
        return code, stats

    code, stats = asyncio.run(go())
    assert code == 1009
    assert stats.reconnects == 1
    sessions = rest(server.http, "GET", "/api/v1/sessions?robot=r1")
    assert len(sessions) == 1 and sessions[0]["last_seq"] == 9 and sessions[0]["frames_processed"] == 10


def test_full_queue_drops_oldest_and_counts(server_factory: Any, tmp_path: Path, sequence_dir: Path) -> None:
    server = server_factory(f"sqlite:///{tmp_path / 'db.sqlite'}", SEMMAP_QUEUE_FRAMES="2").start()
    src, hello, frames = messages(sequence_dir, 60)
    ensure_map(server.ws, src)
    packed = [(f["seq"], pack(f)) for f in frames]
    acks: list[Ack] = []

    async def go() -> Any:
        async with RobotClient(server.ws, "r1", hello, on_ack=acks.append) as client:
            return await stream_frames(client, packed, window=None)  # a camera: never waits

    stats = asyncio.run(go())
    assert stats.dropped > 0, "the burst never filled the queue"
    assert sorted(a.seq for a in acks) == list(range(60)), "every frame gets exactly one ack"
    dropped = {a.seq for a in acks if a.status is AckStatus.DROPPED}
    assert frames[-1]["seq"] not in dropped, "latest wins: the newest frame is processed"
    robot = rest(server.http, "GET", "/api/v1/robots/r1")
    assert robot["frames_dropped"] == len(dropped) == stats.dropped
    assert robot["frames_processed"] == 60 - len(dropped)


def test_text_message_closes_with_1003(server_factory: Any, tmp_path: Path) -> None:
    server = server_factory(f"sqlite:///{tmp_path / 'db.sqlite'}").start()

    async def go() -> int | None:
        async with websockets.connect(f"{server.ws}/api/v1/robots/r1/stream") as ws:
            await ws.send("hello as text")
            with pytest.raises(websockets.ConnectionClosed) as info:
                await asyncio.wait_for(ws.recv(), 10)
            return info.value.rcvd.code if info.value.rcvd else None

    assert asyncio.run(go()) == 1003


def test_keys_and_roles(server_factory: Any, tmp_path: Path, sequence_dir: Path) -> None:
    import subprocess
    import sys

    db = f"sqlite:///{tmp_path / 'db.sqlite'}"
    env = {"SEMMAP_DATABASE_URL": db}
    import os

    def key(*args: str) -> str:
        out = subprocess.run(
            [sys.executable, "-m", "app.cli", "keys", "create", *args],
            env={**os.environ, **env},
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        return out.strip().splitlines()[-1]

    admin = key("--name", "ops", "--role", "admin")
    server = server_factory(db).start()
    with pytest.raises(ClientError, match="HTTP 401 unauthorized"):
        rest(server.http, "GET", "/api/v1/maps")
    with pytest.raises(ClientError, match="HTTP 401 unauthorized: this API key is unknown"):
        rest(server.http, "GET", "/api/v1/maps", "smk_wrong")
    src, hello, frames = messages(sequence_dir, 8)
    m = ensure_map(server.ws, src, admin)
    op = rest(server.http, "POST", "/api/v1/keys", admin, body={"name": "alice", "role": "operator"})["key"]
    robot = rest(
        server.http,
        "POST",
        "/api/v1/keys",
        admin,
        body={"name": "r1", "role": "robot", "robot_id": "r1", "map_id": m["id"]},
    )["key"]
    assert rest(server.http, "GET", "/api/v1/maps", op)[0]["name"] == src.map_name
    with pytest.raises(ClientError, match="HTTP 403 forbidden"):
        rest(server.http, "POST", "/api/v1/maps", op, body={"name": "x"})
    with pytest.raises(ClientError, match="HTTP 403 forbidden"):
        rest(server.http, "GET", "/api/v1/maps", robot)

    async def connect(robot_id: str, k: str | None) -> Any:
        c = RobotClient(server.ws, robot_id, hello, k)
        await c.connect()
        stats = await stream_frames(c, frames)
        await c.close()
        return stats

    assert asyncio.run(connect("r1", robot)).accepted == 8
    with pytest.raises(ClientError):
        asyncio.run(connect("r2", robot))  # a robot key streams only as its own robot
    with pytest.raises(ClientError):
        asyncio.run(connect("r1", None))
    ready = rest(server.http, "GET", "/api/v1/ready", op)
    assert ready["dev_mode"] is False

    # A key limited to one map sees that map only.
    other = rest(server.http, "POST", "/api/v1/maps", admin, body={"name": "other-floor"})
    scoped = rest(
        server.http, "POST", "/api/v1/keys", admin, body={"name": "bob", "role": "operator", "map_id": m["id"]}
    )
    assert [x["name"] for x in rest(server.http, "GET", "/api/v1/maps", scoped["key"])] == [src.map_name]
    with pytest.raises(ClientError, match="HTTP 403 forbidden"):
        rest(server.http, "GET", f"/api/v1/maps/{other['id']}", scoped["key"])
    with pytest.raises(ClientError, match="HTTP 400 invalid_input: map_id 999: no such map"):
        rest(server.http, "POST", "/api/v1/keys", admin, body={"name": "x", "role": "operator", "map_id": 999})
    with pytest.raises(ClientError, match="HTTP 422"):
        rest(server.http, "GET", "/api/v1/landmarks/99999999999999999999", admin)

    # A refused robot gets the close code and reason, not a bare HTTP 403.
    async def refused() -> tuple[int | None, str]:
        c = RobotClient(server.ws, "r2", hello, robot)
        with pytest.raises(ClientError, match="4403"):
            await c.connect()
        return 4403, ""

    asyncio.run(refused())


def test_refuses_to_serve_beyond_loopback_without_keys(tmp_path: Path) -> None:
    import os
    import subprocess
    import sys

    r = subprocess.run(
        [sys.executable, "-m", "app.cli", "serve", "--host", "0.0.0.0", "--port", "1", "--database-url",
         f"sqlite:///{tmp_path / 'db.sqlite'}"],
        capture_output=True, text=True, timeout=60, env=dict(os.environ),
    )  # fmt: skip
    assert r.returncode != 0
    assert "refusing to serve on 0.0.0.0 without API keys" in r.stderr + r.stdout


def test_a_restarted_robot_starts_a_new_session_a_reconnect_continues(
    server_factory: Any, tmp_path: Path, sequence_dir: Path
) -> None:
    server = server_factory(f"sqlite:///{tmp_path / 'db.sqlite'}").start()
    src, hello, frames = messages(sequence_dir, 12)
    ensure_map(server.ws, src)

    async def go() -> tuple[Any, Any, Any]:
        first = RobotClient(server.ws, "r1", hello)
        await first.connect()
        await stream_frames(first, frames[:6])
        await first.close(bye=False)  # the robot process dies: no bye
        # The same client object reconnecting (it knows its session) continues after frame 5.
        await first.connect()
        resumed = dict(first.welcome)
        dup = await stream_frames(first, frames[:8])
        await first.close(bye=False)
        # A restarted robot process numbers its frames from 0 again: a new session, all mapped.
        fresh = RobotClient(server.ws, "r1", hello)
        await fresh.connect()
        new = dict(fresh.welcome)
        stats = await stream_frames(fresh, frames)
        await fresh.close()
        return resumed, (dup, new), stats

    resumed, (dup, new), stats = asyncio.run(go())
    assert resumed["resumed"] is True and resumed["last_seq"] == 5
    assert dup.accepted == 6 + 2  # frames 6 and 7 were new; 0-5 were skipped by the client
    assert new["resumed"] is False and new["last_seq"] == -1 and new["session_id"] != resumed["session_id"]
    assert stats.accepted == 12 and stats is not dup
    # The server ends a session when it sees the socket close, just after the client returns: poll briefly.
    deadline = time.monotonic() + 10.0
    while True:
        sessions = rest(server.http, "GET", "/api/v1/sessions?robot=r1")
        if all(s["ended_at"] is not None for s in sessions) or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    assert [s["last_seq"] for s in sessions] == [7, 11]
    assert sessions[0]["ended_at"] is not None and sessions[1]["ended_at"] is not None


def _peak_rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmHWM in /proc/PID/status")


def test_small_frames_cannot_force_huge_decodes(server_factory: Any, tmp_path: Path, sequence_dir: Path) -> None:
    """Thousands of tiny masks, too many detections, a camera too large: each refused with an error
    reply before the work, on a connection that stays open and goes on mapping."""
    server = server_factory(f"sqlite:///{tmp_path / 'db.sqlite'}", SEMMAP_MAX_DETECTIONS="8").start()
    src, hello, frames = messages(sequence_dir, 6)
    ensure_map(server.ws, src)
    w, h = hello["camera_info"]["width"], hello["camera_info"]["height"]
    url = f"{server.ws}/api/v1/robots/r1/stream"
    assert server.proc is not None
    pid = server.proc.pid

    async def go() -> None:
        async with websockets.connect(url, max_size=None, compression=None) as ws:
            huge = {**hello, "camera_info": {**hello["camera_info"], "width": 100_000, "height": 100_000}}
            await ws.send(pack(huge))
            err = await _recv_until(ws, "error")
            assert err["code"] == "bad_camera_info" and "100000x100000 image is larger" in err["message"]
            await ws.send(pack(hello))
            await _recv_until(ws, "welcome")

            async def accepted(f: dict[str, Any]) -> None:
                await ws.send(pack(f))
                ack = await _recv_until(ws, "ack", f["seq"])
                assert ack["status"] == "accepted", ack

            await accepted(frames[0])
            before = _peak_rss_mb(pid)
            bomb = dict(frames[1])
            bomb["depth"] = encode_depth_blob(np.zeros((h, w), np.uint16), "raw+zstd")
            bomb["detections"] = [{"class": "bench", "score": 0.9, "rle": [w * h]}] * 2000
            data = pack(bomb)
            assert len(data) < 100_000
            await ws.send(data)
            err = await _recv_until(ws, "error", 1)
            assert err["code"] == "too_many_detections" and "2000 detections" in err["message"], err
            assert (await _recv_until(ws, "ack", 1))["status"] == "rejected"
            few = dict(frames[2])
            few["detections"] = [{"class": "bench", "score": 0.9, "rle": [w * h]}] * 9
            await ws.send(pack(few))
            err = await _recv_until(ws, "error", 2)
            assert err["code"] == "too_many_detections" and "at most 8 per frame" in err["message"], err
            await accepted(frames[3])
            grown = _peak_rss_mb(pid) - before
            assert grown < 100, f"the server's peak memory grew by {grown:.0f} MB for refused frames"

    asyncio.run(go())
    robot = rest(server.http, "GET", "/api/v1/robots/r1")
    assert robot["frames_processed"] == 2 and robot["frames_rejected"] == 2


def test_bad_tf_edges_are_refused_and_the_robot_goes_on(
    server_factory: Any, tmp_path: Path, sequence_dir: Path
) -> None:
    """A second parent, parent == child, a cycle: each frame refused with an error reply on an open
    connection; the client does not resend it and later frames are mapped (the cycle was not kept)."""
    from app.protocol import tf_fields

    server = server_factory(f"sqlite:///{tmp_path / 'db.sqlite'}").start()
    src, hello, frames = messages(sequence_dir, 14)
    ensure_map(server.ws, src)
    bad = {
        3: ("map", "base_link", "already has parent 'odom'; refusing second parent 'map'"),
        5: ("odom", "odom", "two different non-empty frame names"),
        7: ("camera_optical", "map", "would close a cycle: 'map' is already an ancestor of 'camera_optical'"),
    }
    for seq, (parent, child, _) in bad.items():
        f = frames[seq] = dict(frames[seq])
        f["tf"] = [*f["tf"], tf_fields(parent, child, f["stamp_ns"], np.eye(4))]

    async def go() -> Any:
        async with RobotClient(server.ws, "r1", hello) as client:
            return await asyncio.wait_for(stream_frames(client, frames, window=2, reconnect_s=10), 90)

    stats = asyncio.run(go())
    assert stats.reconnects == 0 and stats.accepted == 11 and stats.rejected == 3, stats
    errors = {e.seq: e for e in stats.errors}
    assert sorted(errors) == sorted(bad)
    for seq, (_, _, text) in bad.items():
        assert errors[seq].code == "bad_tf" and text in errors[seq].message, errors[seq]
    robot = rest(server.http, "GET", "/api/v1/robots/r1")
    assert robot["frames_processed"] == 11 and robot["frames_rejected"] == 3
    sessions = rest(server.http, "GET", "/api/v1/sessions?robot=r1")
    assert [s["last_seq"] for s in sessions] == [13]


def test_a_rejected_frame_never_moves_the_sessions_sequence_number(
    server_factory: Any, tmp_path: Path, sequence_dir: Path
) -> None:
    """Frames with any seq that are rejected (out of range, bad depth) and a TF cycle between frames
    leave the session as it was: later frames are mapped, not duplicates, and a resumed session
    continues after the last frame mapped."""
    from app.protocol import tf_fields

    server = server_factory(f"sqlite:///{tmp_path / 'db.sqlite'}").start()
    src, hello, frames = messages(sequence_dir, 8)
    ensure_map(server.ws, src)
    url = f"{server.ws}/api/v1/robots/r1/stream"

    async def accepted(ws: Any, f: dict[str, Any]) -> None:
        await ws.send(pack(f))
        ack = await _recv_until(ws, "ack", f["seq"])
        assert ack["status"] == "accepted", ack

    async def go() -> dict[str, Any]:
        async with websockets.connect(url, max_size=None, compression=None) as ws:
            await ws.send(pack(hello))
            welcome = await _recv_until(ws, "welcome")
            for f in frames[:3]:
                await accepted(ws, f)
            for seq in (2**63 - 1, 2**53):  # beyond the range: refused on receipt
                await ws.send(pack({**frames[3], "seq": seq}))
                err = await _recv_until(ws, "error", seq)
                assert err["code"] == "bad_frame" and "[0, 2^53)" in err["message"], err
                assert (await _recv_until(ws, "ack", seq))["status"] == "rejected"
            late = {**frames[3], "seq": 1000, "depth": encode_depth_blob(np.zeros((10, 10), np.uint16), "png16")}
            await ws.send(pack(late))  # in range, rejected by the worker
            assert (await _recv_until(ws, "error", 1000))["code"] == "bad_depth"
            assert (await _recv_until(ws, "ack", 1000))["status"] == "rejected"
            cycle = tf_fields("camera_optical", "map", frames[3]["stamp_ns"], np.eye(4))
            await ws.send(pack({"type": "tf", "v": 1, "edges": [cycle]}))
            err = await _recv_until(ws, "error")
            assert err["code"] == "bad_tf" and "would close a cycle" in err["message"] and err["seq"] is None
            for f in frames[3:6]:
                await accepted(ws, f)
            await ws.send(pack(frames[5]))
            dup = await _recv_until(ws, "ack", 5)
            assert dup["status"] == "duplicate" and dup["reason"] == "seq <= 5"
        # The connection is lost (no bye); the robot comes back and continues its session.
        async with websockets.connect(url, max_size=None, compression=None) as ws:
            await ws.send(pack({**hello, "session_id": welcome["session_id"]}))
            resumed = await _recv_until(ws, "welcome")
            await accepted(ws, frames[6])
            await ws.send(pack({"type": "bye", "v": 1}))
            return resumed

    resumed = asyncio.run(go())
    assert resumed["resumed"] is True and resumed["last_seq"] == 5, resumed
    sessions = rest(server.http, "GET", "/api/v1/sessions?robot=r1")
    assert [(s["last_seq"], s["frames_processed"]) for s in sessions] == [(6, 7)]
