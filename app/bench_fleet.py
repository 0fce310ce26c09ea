"""Capacity of a fleet deployment (``semmap bench fleet``): real ``semmap serve`` replicas on loopback against
a fresh PostgreSQL database each run, M robots streaming recorded 640x480 frames (edge detections) to K maps,
robot i to map i mod K through replica i mod N (a replica that does not own the map sends the robot on).

Reports aggregate frames/s, per-robot server latency p50/p95/p99 and dropped frames for each replica count,
with the first count (1 by default) as the baseline measured in the same invocation.
"""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import tempfile
import time
import urllib.request
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def _database(admin_url: str) -> tuple[str, Callable[[], None]]:
    from sqlalchemy import create_engine, text

    admin = create_engine(admin_url, isolation_level="AUTOCOMMIT")
    name = f"semmap_bench_{uuid.uuid4().hex[:10]}"
    with admin.connect() as c:
        c.execute(text(f'CREATE DATABASE "{name}"'))

    def drop() -> None:
        with admin.connect() as c:
            c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()

    return admin_url.rsplit("/", 1)[0] + "/" + name, drop


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _start(db_url: str, log_dir: Path, k: int) -> tuple[subprocess.Popen[bytes], str]:
    port = _free_port()
    base = f"http://127.0.0.1:{port}"
    env = {**os.environ, "SEMMAP_DATABASE_URL": db_url, "SEMMAP_VIEWER": "0", "SEMMAP_ADVERTISE_URL": base}
    log = open(log_dir / f"replica-{k}.log", "wb")  # noqa: SIM115 - the server's log, closed with the process
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve", "--host", "127.0.0.1", "--port", str(port)],
        cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT,
    )  # fmt: skip
    deadline = time.monotonic() + 90
    while True:
        try:
            urllib.request.urlopen(base + "/api/v1/health", timeout=1).read()
            return proc, base
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                proc.kill()
                text = (log_dir / f"replica-{k}.log").read_text(errors="replace")[-3000:]
                raise RuntimeError(f"replica {k} did not start:\n{text}") from None
            time.sleep(0.1)


def _slow_writes(db_url: str, ms: float) -> None:
    from sqlalchemy import create_engine, text

    engine = create_engine(db_url)
    with engine.begin() as c:
        c.execute(
            text(
                "CREATE FUNCTION semmap_bench_latency() RETURNS trigger AS $$ BEGIN PERFORM pg_sleep("
                f"{ms / 1000.0:.6f}); RETURN NEW; END $$ LANGUAGE plpgsql; CREATE TRIGGER semmap_bench_latency "
                "BEFORE UPDATE ON mapping_sessions FOR EACH ROW EXECUTE FUNCTION semmap_bench_latency()"
            )
        )
    engine.dispose()


def run(
    replicas: int,
    robots: int,
    maps: int,
    src: Any,
    hello: dict[str, Any],
    packed: list[tuple[int, bytes]],
    admin_url: str,
    window: int,
    rate_hz: float | None,
    db_latency_ms: float = 0.0,
) -> dict[str, Any]:
    """One fleet run on a fresh database: aggregate frames/s, latency percentiles, drops. ``db_latency_ms``
    adds that long to each frame's write (a trigger sleeping in its transaction), as a database across a
    network would."""
    from app.client import RobotClient, stream_frames
    from app.simrobot import ensure_map

    db_url, drop = _database(admin_url)
    procs: list[subprocess.Popen[bytes]] = []
    try:
        with tempfile.TemporaryDirectory() as tmp:
            bases = []
            for k in range(replicas):
                proc, base = _start(db_url, Path(tmp), k)
                procs.append(proc)
                bases.append(base)
            if db_latency_ms > 0:
                _slow_writes(db_url, db_latency_ms)
            names = [f"bench-floor-{j}" for j in range(maps)]
            for name in names:
                ensure_map(bases[0], src, name=name)
            warm = min(10, len(packed) // 5)

            async def one(i: int) -> tuple[Any, float, float]:
                urls = [bases[(i + j) % replicas].replace("http://", "ws://") for j in range(replicas)]
                h = {**hello, "map": names[i % maps]}
                async with RobotClient(urls, f"bench-{i}", h) as client:
                    await stream_frames(client, packed[:warm], window=window)
                    t0 = time.perf_counter()
                    await stream_frames(client, packed[warm:], rate_hz=rate_hz, window=window)
                    return client.stats, t0, time.perf_counter()

            async def all_robots() -> list[tuple[Any, float, float]]:
                return await asyncio.gather(*(one(i) for i in range(robots)))

            results = asyncio.run(all_robots())
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
        drop()
    start = min(t0 for _, t0, _ in results)
    end = max(t1 for _, _, t1 in results)
    n = len(packed) - warm
    lat = np.concatenate([np.asarray(s.latency_ms[warm:] or [np.nan]) for s, _, _ in results])
    lat = lat[np.isfinite(lat)]
    per_robot = []
    for i, (s, t0, t1) in enumerate(results):
        own = np.asarray(s.latency_ms[warm:] or [np.nan])
        per_robot.append(
            {
                "robot": f"bench-{i}",
                "map": names[i % maps],
                "fps": n / (t1 - t0),
                "accepted": s.accepted - warm,
                "dropped": s.dropped,
                "rejected": s.rejected,
                "redirects": s.redirects,
                "latency_ms_p50": float(np.nanpercentile(own, 50)),
            }
        )
    return {
        "replicas": replicas,
        "robots": robots,
        "maps": maps,
        "frames_per_robot": n,
        "aggregate_fps": sum(r["accepted"] for r in per_robot) / (end - start),
        "latency_ms": {q: float(np.percentile(lat, int(q[1:]))) if lat.size else None for q in ("p50", "p95", "p99")},
        "dropped": sum(r["dropped"] for r in per_robot),
        "rejected": sum(r["rejected"] for r in per_robot),
        "per_robot": per_robot,
    }


def measure(
    replica_counts: list[int],
    robots: int,
    maps: int,
    n_frames: int,
    seed: int,
    admin_url: str,
    window: int,
    rate_hz: float | None,
    db_latency_ms: float = 0.0,
    progress: Callable[[str], None] = print,
) -> dict[str, Any]:
    from app.protocol import pack
    from app.simrobot import frame_messages, live_source

    progress(f"rendering {n_frames} frames of building {seed} at 640x480 ...")
    src = live_source(seed, "default", (640, 480), n_frames)
    frames = list(frame_messages(src, color=False, depth_format="raw+zstd", detections=True))
    packed = [(f["seq"], pack(f)) for f in frames]
    runs = []
    for n in replica_counts:
        progress(f"{n} replica(s), {robots} robots on {maps} map(s) ...")
        runs.append(run(n, robots, maps, src, src.hello(), packed, admin_url, window, rate_hz, db_latency_ms))
    base = runs[0]["aggregate_fps"]
    for r in runs:
        r["ratio_to_baseline"] = r["aggregate_fps"] / base if base else None
    return {"baseline_replicas": replica_counts[0], "db_latency_ms": db_latency_ms, "runs": runs}
