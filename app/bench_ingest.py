"""The whole service path for one robot at 640x480, measured (``semmap bench ingest``, ``app.cli.bench``).

websocket -> msgpack -> decode (PNG-16 depth, JPEG colour, RLE masks) -> detect -> register ->
database -> ack. The server is ``semmap serve`` in its own process on loopback with a fresh SQLite
database; the robot side streams pre-encoded frames (so the client's encoding is not measured) with
a window of unacknowledged frames, i.e. as fast as the server sustains. The baseline, measured in the
same run on the same frames, is the engine alone in this process (decode + map_frame, no network,
no database): the ratio is what the service costs on top of the engine.
"""

from __future__ import annotations

import asyncio
import os
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def _frames(
    n: int, seed: int, with_detections: bool, depth_format: str
) -> tuple[Any, dict[str, Any], list[dict[str, Any]]]:
    from app.simrobot import frame_messages, live_source

    src = live_source(seed, "default", (640, 480), n)
    msgs = frame_messages(src, color=True, depth_format=depth_format, detections=with_detections)
    return src, src.hello(), list(msgs)


def _engine_only(hello_msg: dict[str, Any], frames: list[dict[str, Any]], detector: Any) -> dict[str, Any]:
    from app.protocol import decode_frame, pack, parse_hello, parse_tf_edges, unpack
    from app.service import registrar_config
    from app.settings import Settings
    from engine.pipeline import map_frame
    from engine.registration import Registrar
    from engine.tf import TransformBuffer

    hello = parse_hello(unpack(pack(hello_msg)))
    tf = TransformBuffer(cache_ns=30_000_000_000)
    tf.add(hello.base_frame, hello.camera_frame, 0, hello.T_base_camera, static=True)
    # the registrar settings the service subprocess will run with (its environment is this one's)
    settings = Settings()
    reg = Registrar(registrar_config(settings, detector.class_confirm if detector is not None else None))
    packed = [pack(f) for f in frames]
    times = []
    for raw in packed:
        t0 = time.perf_counter()
        msg = unpack(raw)
        for e in parse_tf_edges(msg.get("tf")):
            tf.add(e.parent, e.child, e.stamp_ns, e.T)
        f = decode_frame(msg, hello)
        weak = None
        if f.detections is not None:
            det = f.detections
        else:  # as the service's worker does
            det, weak = detector.split(f.color, settings.detector_weak_conf)
        T = tf.lookup(hello.fixed_frame, hello.camera_frame, f.stamp_ns)
        map_frame(reg, det, f.depth_m, hello.intrinsics, T, f.stamp_ns, weak=weak)
        times.append(time.perf_counter() - t0)
    ms = np.asarray(times) * 1000
    return {
        "fps": len(times) / float(ms.sum() / 1000),
        "median_ms": float(np.median(ms)),
        "landmarks": len(reg.landmarks()),
    }


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _service(
    src: Any, hello: dict[str, Any], frames: list[dict[str, Any]], env: dict[str, str], window: int
) -> dict[str, Any]:
    from app.client import RobotClient, rest, stream_frames
    from app.protocol import pack
    from app.simrobot import ensure_map

    port = _free_port()
    with tempfile.TemporaryDirectory() as tmp:
        full_env = {**os.environ, "SEMMAP_DATABASE_URL": f"sqlite:///{tmp}/bench.db", **env}
        log = open(Path(tmp) / "server.log", "wb")  # noqa: SIM115
        proc = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "serve", "--host", "127.0.0.1", "--port", str(port)],
            cwd=ROOT, env=full_env, stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
        base = f"http://127.0.0.1:{port}"
        try:
            deadline = time.monotonic() + 60
            while True:
                try:
                    urllib.request.urlopen(base + "/api/v1/health", timeout=1).read()
                    break
                except OSError:
                    if proc.poll() is not None or time.monotonic() > deadline:
                        raise RuntimeError(
                            "bench server did not start:\n" + (Path(tmp) / "server.log").read_text()[-3000:]
                        ) from None
                    time.sleep(0.1)
            ensure_map(base, src)
            packed = [(f["seq"], pack(f)) for f in frames]
            warm = min(10, len(packed) // 5)

            async def go() -> tuple[Any, float]:
                async with RobotClient(f"ws://127.0.0.1:{port}", "bench", hello) as client:
                    await stream_frames(client, packed[:warm], window=window)
                    t0 = time.perf_counter()
                    stats = await stream_frames(client, packed[warm:], window=window)
                    return stats, time.perf_counter() - t0

            stats, wall = asyncio.run(go())
            robot = rest(base, "GET", "/api/v1/robots/bench")
        finally:
            proc.terminate()
            proc.wait(20)
    n = len(frames) - warm
    lat = stats.latency_ms[warm:] or stats.latency_ms
    rtt = stats.rtt_ms[warm:] or stats.rtt_ms
    return {
        "frames": n,
        "fps": n / wall,
        "accepted": stats.accepted,
        "dropped": stats.dropped,
        "rejected": stats.rejected,
        "server_latency_ms": {"p50": float(np.percentile(lat, 50)), "p95": float(np.percentile(lat, 95))},
        "round_trip_ms": {"p50": float(np.percentile(rtt, 50)), "p95": float(np.percentile(rtt, 95))},
        "stage_ms_p50": robot.get("stage_ms_p50", {}),
        "landmarks": robot.get("landmark_events"),
    }


def measure(
    n_frames: int,
    seed: int,
    with_detections: bool,
    depth_format: str,
    detector: Any,
    env: dict[str, str],
    window: int,
    repeat: int,
) -> dict[str, Any]:
    """One path (oracle detections from the robot when ``with_detections``, else ``detector`` on the server):
    the engine alone in this process, then ``repeat`` service runs on the same frames, and their ratio.
    ``env`` is added to the server's environment (its detector settings)."""
    src, hello, frames = _frames(n_frames, seed, with_detections, depth_format)
    base = _engine_only(hello, frames, detector)
    runs = [_service(src, hello, frames, env, window) for _ in range(repeat)]
    fps = statistics.median(r["fps"] for r in runs)
    return {
        "engine_only": base,
        "service_runs": runs,
        "service_fps_median": fps,
        "ratio_service_to_engine": fps / base["fps"],
    }
