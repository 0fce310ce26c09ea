"""Several ``semmap serve`` replicas on one PostgreSQL database (real servers on loopback): map leases,
redirects, corrections through any replica, events across replicas, failover after SIGKILL, fencing after
SIGSTOP; and the single-process rule for SQLite."""

from __future__ import annotations

import asyncio
import collections
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import pytest

from app.client import ClientStats, RobotClient, rest, stream_frames
from app.protocol import Ack
from app.simrobot import ensure_map
from tests.app.conftest import ROOT, free_port
from tests.app.helpers import messages

LEASE_S = "2"
BAD_LOG = ("UniqueViolation", "deadlock", "internal_error", "Traceback")


def _get(url: str) -> Any:
    with urllib.request.urlopen(url, timeout=30) as r:
        return json.loads(r.read())


def _patch(url: str, body: dict[str, Any]) -> int:
    req = urllib.request.Request(
        url, data=json.dumps(body).encode(), method="PATCH", headers={"Content-Type": "application/json"}
    )
    try:
        with urllib.request.urlopen(req, timeout=60) as r:
            return int(r.status)
    except urllib.error.HTTPError as err:
        return int(err.code)
    except OSError:  # a replica killed or paused meanwhile
        return 0


def _wait(cond: Any, timeout: float, what: str) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = cond()
        if got:
            return got
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def _replicas(server_factory: Any, db_url: str, n: int) -> list[Any]:
    servers = []
    for _ in range(n):
        s = server_factory(db_url, SEMMAP_LEASE_S=LEASE_S)
        s.env["SEMMAP_ADVERTISE_URL"] = s.http
        servers.append(s.start())
    return servers


def _owner(servers: list[Any], map_id: int) -> Any:
    from sqlalchemy import create_engine, text

    engine = create_engine(servers[0].db_url)
    try:
        with engine.connect() as c:
            url = c.execute(text("SELECT url FROM map_leases WHERE map_id = :m"), {"m": map_id}).scalar()
    finally:
        engine.dispose()
    return next((s for s in servers if s.http == url), None)


def _clean_logs(servers: list[Any]) -> None:
    for s in servers:
        text = s.log_path.read_text(errors="replace")
        for bad in BAD_LOG:
            assert bad not in text, f"{bad} in the log of the replica at {s.http}:\n{s.log()}"


class Robot:
    """A robot streaming a recorded patrol through RobotClient, counting every ack by seq."""

    def __init__(self, urls: list[str], robot_id: str, hello: dict[str, Any], frames: list[dict[str, Any]]) -> None:
        self.urls, self.robot_id, self.hello, self.frames = urls, robot_id, hello, frames
        self.acks: collections.Counter[int] = collections.Counter()
        self.stats: ClientStats | None = None
        self.progress = 0

    def on_ack(self, ack: Ack) -> None:
        self.acks[ack.seq] += 1

    async def run(self, rate_hz: float) -> None:
        def seen(n: int) -> None:
            self.progress = n

        async with RobotClient(self.urls, self.robot_id, self.hello, on_ack=self.on_ack) as client:
            self.stats = await stream_frames(
                client, self.frames, rate_hz=rate_hz, window=4, reconnect_s=90, progress=seen
            )

    def check_exactly_once(self) -> None:
        seqs = [f["seq"] for f in self.frames]
        missing = [s for s in seqs if self.acks[s] == 0]
        twice = {s: n for s, n in self.acks.items() if n > 1}
        assert not missing and not twice, f"{self.robot_id}: frames never acked {missing[:10]}, acked twice {twice}"


def _landmark_set(server: Any, map_name: str) -> list[tuple[str, float, float]]:
    lms = _get(f"{server.http}/api/v1/maps/{map_name}/landmarks")
    return sorted((lm["class_name"], lm["footprint"]["cx"], lm["footprint"]["cy"]) for lm in lms)


def _same_objects(a: list[tuple[str, float, float]], b: list[tuple[str, float, float]], tol: float = 0.3) -> None:
    assert collections.Counter(c for c, _, _ in a) == collections.Counter(c for c, _, _ in b), (a, b)
    for cls, x, y in a:
        assert any(c == cls and abs(x - u) < tol and abs(y - v) < tol for c, u, v in b), f"{cls} at {x:.2f},{y:.2f}"


def _run_fleet(robots: list[Robot], rate_hz: float) -> None:
    async def go() -> None:
        await asyncio.gather(*(r.run(rate_hz) for r in robots))

    asyncio.run(go())


# ---------------------------------------------------------------------------------------------------- SQLite
def test_a_second_server_on_one_sqlite_file_is_refused(tmp_path: Path, server_factory: Any) -> None:
    db = f"sqlite:///{tmp_path / 'one.db'}"
    first = server_factory(db).start()
    port = free_port()
    out = subprocess.run(
        [sys.executable, "-m", "app.cli", "serve", "--host", "127.0.0.1", "--port", str(port)],
        cwd=ROOT,
        env={**os.environ, "SEMMAP_DATABASE_URL": db, "SEMMAP_VIEWER": "0"},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode != 0
    assert "in use by another semmap server" in out.stderr and "PostgreSQL" in out.stderr, out.stderr
    assert "Traceback" not in out.stderr
    assert _get(first.http + "/api/v1/health")["status"] == "ok"  # the first one is unharmed
    first.stop()
    second = server_factory(db).start()  # the file is free once the first has stopped
    assert _get(second.http + "/api/v1/health")["status"] == "ok"


# ---------------------------------------------------------------------------------------------------- PostgreSQL
def test_a_lease_taken_over_fences_its_old_owner(pg_url: str) -> None:
    """Two services in this process on one database: the owner's lease expires (as when it is paused), the
    other takes the map, and every write through the old owner's engine is refused before it writes."""
    from sqlalchemy import create_engine, text

    from app.db.models import MapRow
    from app.leases import LeaseLost, NotOwner
    from app.service import Service
    from app.settings import Settings

    a = Service(Settings(database_url=pg_url, viewer=False, advertise_url="http://127.0.0.1:1", lease_s=30))
    b = Service(Settings(database_url=pg_url, viewer=False, advertise_url="http://127.0.0.1:2", lease_s=30))
    try:
        with a.sessions.begin() as db:
            row = MapRow(name="floor")
            db.add(row)
            db.flush()
            map_id = row.id
        old = a.map_worker(map_id)
        with pytest.raises(NotOwner) as refused:
            b.map_worker(map_id)
        assert refused.value.url == "http://127.0.0.1:1"
        assert old.correct(lambda reg: [], "test") == []  # the owner writes

        engine = create_engine(pg_url)
        with engine.begin() as c:  # a's lease runs out (a paused past it)
            c.execute(text("UPDATE map_leases SET expires_at = 0 WHERE map_id = :m"), {"m": map_id})
        new = b.map_worker(map_id)
        assert new.lease.token == old.lease.token + 1
        with pytest.raises(LeaseLost):
            old.correct(lambda reg: [], "test")
        with pytest.raises(LeaseLost), a.sessions.begin() as db:
            old.commit_writes(db, [], [], None)
        with engine.connect() as c:
            owner, token = c.execute(text("SELECT url, token FROM map_leases WHERE map_id = :m"), {"m": map_id}).one()
        engine.dispose()
        assert (owner, token) == ("http://127.0.0.1:2", new.lease.token)  # the refused writes renewed nothing
        a.lease_lost(old.lease)
        with pytest.raises(NotOwner):
            a.map_worker(map_id)  # a sends robots and corrections to b now
        assert new.correct(lambda reg: [], "test") == []
    finally:
        a.close()
        b.close()


@pytest.mark.slow
def test_a_robot_is_sent_to_the_owner_and_events_reach_every_replica(
    pg_url: str, server_factory: Any, sequence_dir: Path
) -> None:
    a, b = _replicas(server_factory, pg_url, 2)
    src, hello, frames = messages(sequence_dir, 60)
    info = ensure_map(a.http, src)

    seen_b: list[dict[str, Any]] = []
    ready, stop = threading.Event(), threading.Event()

    async def watch() -> None:
        import websockets

        async with websockets.connect(f"{b.ws}/api/v1/events") as ws:
            ready.set()
            while not stop.is_set():
                try:
                    seen_b.append(json.loads(await asyncio.wait_for(ws.recv(), 0.5)))
                except TimeoutError:
                    continue

    watcher = threading.Thread(target=lambda: asyncio.run(watch()), daemon=True)
    watcher.start()
    assert ready.wait(30)

    # r1 says hello to a, which takes the map's lease; r2 says hello to b and is sent to a.
    r1 = Robot([a.ws], "r1", hello, frames[:30])
    _run_fleet([r1], 20)
    assert _owner([a, b], info["id"]) is a
    r2 = Robot([b.ws], "r2", hello, frames[30:])
    _run_fleet([r2], 20)
    assert r2.stats is not None and r2.stats.redirects >= 1 and r2.stats.accepted == len(frames) - 30
    r1.check_exactly_once()
    r2.check_exactly_once()

    # Events of robots streaming to a reach a dashboard connected to b.
    _wait(lambda: any(e.get("type") == "landmark" for e in seen_b), 30, "a landmark event on replica b")
    robots = {e.get("robot_id") for e in seen_b if e.get("type") in ("robot", "pose")}
    assert {"r1", "r2"} <= robots, robots

    # A correction through b reaches a's engine (forwarded) and is seen through both.
    lm = _get(f"{b.http}/api/v1/maps/{src.map_name}/landmarks")[0]
    assert _patch(f"{b.http}/api/v1/landmarks/{lm['id']}", {"verified": True}) == 200
    for s in (a, b):
        assert _get(f"{s.http}/api/v1/landmarks/{lm['id']}")["verified"] is True
    assert "forwarded to map" in b.log()

    # A grid uploaded through b reaches the engine a loaded (its doors are placed on the new grid), and the
    # dashboards of both replicas hear of it.
    with tempfile.TemporaryDirectory() as tmp:
        y = src.world.occupancy().save(Path(tmp) / "map")
        files = {"yaml": ("map.yaml", y.read_bytes()), "image": ("map.pgm", (Path(tmp) / "map.pgm").read_bytes())}
        rest(b.http, "POST", "/api/v1/maps/import", files=files, fields={"name": src.map_name})
    _wait(lambda: "a grid uploaded through another replica" in a.log(), 30, "the owner to take the new grid")
    _wait(lambda: any(e.get("type") == "grid" and e.get("map_id") == info["id"] for e in seen_b), 30, "a grid event")

    # The map's robots have left, its owner (a) still holds the lease: a deletion through b is a's to make
    # (forwarded: a knows its robots), and the map is gone through both.
    assert _owner([a, b], info["id"]) is a
    req = urllib.request.Request(f"{b.http}/api/v1/maps/{src.map_name}", method="DELETE")
    with urllib.request.urlopen(req, timeout=60) as r:
        assert r.status == 204
    for s in (a, b):
        with pytest.raises(urllib.error.HTTPError, match="404"):
            _get(f"{s.http}/api/v1/maps/{src.map_name}")
    assert "DELETE /api/v1/maps/" in b.log() and "forwarded to map" in b.log()
    stop.set()
    watcher.join(30)
    _clean_logs([a, b])


@pytest.mark.slow
def test_replicas_survive_a_sigkilled_owner(pg_url: str, server_factory: Any, sequence_dir: Path) -> None:
    """Three replicas, two maps, four robots on random replicas, an operator verifying landmarks through
    random replicas, and the owner of one map SIGKILLed mid-stream."""
    src, hello, frames = messages(sequence_dir)
    rng = random.Random(7)

    def fleet(servers: list[Any], kill: bool) -> tuple[list[Robot], dict[int, str]]:
        ensure_map(servers[0].http, src, name="floor-a")
        info_b = ensure_map(servers[0].http, src, name="floor-b")
        robots = []
        for i, floor in enumerate(("floor-a", "floor-a", "floor-b", "floor-b")):
            urls = [s.ws for s in servers]
            rng.shuffle(urls)
            part = frames[:100] if i % 2 == 0 else frames[60:]
            robots.append(Robot(urls, f"r{i + 1}", {**hello, "map": floor}, part))
        verified: dict[int, str] = {}
        done = threading.Event()
        alive = list(servers)

        def operator() -> None:
            while not done.is_set():
                time.sleep(0.7)
                s = rng.choice(alive)
                floor = rng.choice(("floor-a", "floor-b"))
                try:
                    lms = _get(f"{s.http}/api/v1/maps/{floor}/landmarks")
                except OSError:
                    continue
                todo = [lm for lm in lms if lm["id"] not in verified]
                if (
                    todo
                    and _patch(f"{rng.choice(alive).http}/api/v1/landmarks/{todo[0]['id']}", {"verified": True}) == 200
                ):
                    verified[todo[0]["id"]] = floor

        def killer() -> None:
            _wait(lambda: robots[2].progress >= 35, 120, "floor-b's robots under way")
            victim = _owner(servers, info_b["id"])
            assert victim is not None
            alive.remove(victim)
            victim.kill()

        threads = [threading.Thread(target=operator, daemon=True)]
        if kill:
            threads.append(threading.Thread(target=killer, daemon=True))
        for t in threads:
            t.start()
        _run_fleet(robots, 20)
        done.set()
        for t in threads:
            t.join(60)
        return robots, verified

    # The single-server run of the same frames.
    single = _replicas(server_factory, pg_url, 1)
    fleet(single, kill=False)
    expected = {f: _landmark_set(single[0], f) for f in ("floor-a", "floor-b")}
    single[0].stop()

    from sqlalchemy import create_engine, text

    engine = create_engine(pg_url)
    with engine.begin() as c:  # the same database, emptied
        c.execute(text("TRUNCATE maps, robots, mapping_sessions RESTART IDENTITY CASCADE"))
    engine.dispose()

    servers = _replicas(server_factory, pg_url, 3)
    robots, verified = fleet(servers, kill=True)
    alive = [s for s in servers if s.proc is not None and s.proc.poll() is None]
    assert len(alive) == 2, "one replica was to be killed"
    for r in robots:
        r.check_exactly_once()
    assert sum(r.stats.reconnects for r in robots if r.stats) >= 1, "no robot lost its replica"
    for floor in ("floor-a", "floor-b"):
        for s in alive:
            _same_objects(_landmark_set(s, floor), expected[floor])
    assert verified, "the operator verified nothing"
    for lid in verified:
        for s in alive:
            assert _get(f"{s.http}/api/v1/landmarks/{lid}")["verified"] is True, f"verify of {lid} lost"
    _clean_logs(alive)


@pytest.mark.slow
def test_a_paused_owner_cannot_write_after_its_lease_was_taken(
    pg_url: str, server_factory: Any, sequence_dir: Path
) -> None:
    a, b = _replicas(server_factory, pg_url, 2)
    src, hello, frames = messages(sequence_dir, 120)
    ensure_map(a.http, src)
    robot = Robot([a.ws, b.ws], "r1", hello, frames)

    def pause_and_take_over() -> None:
        _wait(lambda: robot.progress >= 40, 120, "the robot under way")
        lm = _get(f"{a.http}/api/v1/maps/{src.map_name}/landmarks")[0]
        assert a.proc is not None
        a.proc.send_signal(signal.SIGSTOP)
        try:
            time.sleep(float(LEASE_S) * 2)  # past a's lease (the database's clock decides, not this sleep)
            # b takes the expired lease to apply the operator's correction.
            status = _wait(
                lambda: _patch(f"{b.http}/api/v1/landmarks/{lm['id']}", {"verified": True}) == 200,
                150,
                "b's correction",
            )
            assert status
            taken.append(lm["id"])
        finally:
            a.proc.send_signal(signal.SIGCONT)

    taken: list[int] = []
    t = threading.Thread(target=pause_and_take_over, daemon=True)
    t.start()
    _run_fleet([robot], 15)
    t.join(120)
    assert taken, "the takeover did not happen"
    robot.check_exactly_once()
    assert robot.stats is not None and robot.stats.reconnects >= 1
    # a resumed with frames of its stale engine queued: none was written, and the correction made on b survives.
    whole = a.log_path.read_text(errors="replace")
    assert "lease lost" in whole or "the map's lease was lost" in whole, a.log()
    for s in (a, b):
        assert _get(f"{s.http}/api/v1/landmarks/{taken[0]}")["verified"] is True
    sessions = _get(f"{b.http}/api/v1/sessions?robot_id=r1")
    assert sessions[0]["last_seq"] == frames[-1]["seq"]
    _clean_logs([a, b])


@pytest.mark.slow
def test_a_failed_write_drops_the_frames_registered_on_it_and_reloads(
    pg_url: str, server_factory: Any, sequence_dir: Path
) -> None:
    """The database refuses landmark writes for a while (a trigger, as a full disk would): those frames are
    rejected as database_error, the frames registered on top of a failed one are not written either, the
    engine reloads from the database, and what the server shows afterwards is what a restart reads back."""
    from sqlalchemy import create_engine, text

    (server,) = _replicas(server_factory, pg_url, 1)
    src, hello, frames = messages(sequence_dir, 120)
    ensure_map(server.http, src)
    engine = create_engine(pg_url)
    fail = text(
        "CREATE FUNCTION semmap_test_fail() RETURNS trigger AS $$ BEGIN RAISE EXCEPTION 'disk full'; END $$ "
        "LANGUAGE plpgsql; CREATE TRIGGER semmap_test_fail BEFORE INSERT OR UPDATE ON landmarks "
        "FOR EACH ROW EXECUTE FUNCTION semmap_test_fail()"
    )
    robots = [Robot([server.ws], f"r{i}", hello, frames) for i in (1, 2)]

    def outage() -> None:
        _wait(lambda: robots[0].progress >= 30, 120, "the robots under way")
        with engine.begin() as c:
            c.execute(fail)
        _wait(lambda: robots[0].progress >= 60, 120, "frames during the outage")
        with engine.begin() as c:
            c.execute(text("DROP TRIGGER semmap_test_fail ON landmarks; DROP FUNCTION semmap_test_fail()"))

    t = threading.Thread(target=outage, daemon=True)
    t.start()
    _run_fleet(robots, 20)
    t.join(60)
    engine.dispose()
    for r in robots:
        r.check_exactly_once()
    rejected = sum(r.stats.rejected for r in robots if r.stats)
    assert rejected >= 1, "no frame met the outage"
    assert "reloading the engine from the database" in server.log()
    assert "internal_error" not in server.log() and "Traceback (most recent" not in server.log().split("disk full")[-1]
    served = _landmark_set(server, src.map_name)
    assert served, "nothing was mapped after the outage"
    server.stop()
    server.start()
    # Memory and database agreed: a restart reads back the same landmarks (fused points are saved every
    # SEMMAP_LANDMARK_FLUSH_S and at shutdown, so positions may have moved by a few centimetres since).
    _same_objects(_landmark_set(server, src.map_name), served, tol=0.1)
