"""Shared by the service tests: the offline reference, a small synchronous streaming helper and the CLI runner."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from app.client import ClientStats, RobotClient, stream_frames
from app.protocol import decode_frame, pack, parse_hello, parse_tf_edges, unpack
from app.simrobot import SimSource, ensure_map, frame_messages, recorded_source
from engine.detections import Detections
from engine.occupancy import OccupancyMap
from engine.pipeline import map_frame
from engine.registration import Registrar, RegistrarConfig
from engine.registration.doorways import Doorways
from engine.tf import TransformBuffer
from tests.app.conftest import ROOT


def messages(sequence: Path, max_frames: int | None = None) -> tuple[SimSource, dict[str, Any], list[dict[str, Any]]]:
    src = recorded_source(sequence, max_frames)
    return src, src.hello(), list(frame_messages(src))


def offline_landmarks(
    hello_msg: dict[str, Any],
    frames: list[dict[str, Any]],
    detector: Callable[[Any], Detections] | None = None,
    config: RegistrarConfig | None = None,
    grid: OccupancyMap | None = None,
    weak_conf: float | None = None,
) -> list[Any]:
    """The engine's result for the same messages, mapped in-process through the same decode path
    (with the frames' own detections, or ``detector`` run on their decoded BGR colour as the server does),
    by a registrar with ``config`` (None: the defaults) placing doors on ``grid`` as the server does with
    the map's grid (``ensure_map`` uploads it as map_server files; this reads it back the same way).
    ``weak_conf``: the detector (a ``ServerDetector``) also gives the registrar its weak detections from this
    score, as the server does with ``detector_weak_conf``."""
    doorways = None
    if grid is not None:
        with tempfile.TemporaryDirectory() as tmp:
            doorways = Doorways(OccupancyMap.load(grid.save(Path(tmp) / "map")))
    hello = parse_hello(unpack(pack(hello_msg)))
    tf = TransformBuffer(cache_ns=30_000_000_000)
    tf.add(hello.base_frame, hello.camera_frame, 0, hello.T_base_camera, static=True)
    reg = Registrar(config, doorways)
    for raw in frames:
        msg = unpack(pack(raw))
        for e in parse_tf_edges(msg.get("tf")):
            tf.add(e.parent, e.child, e.stamp_ns, e.T)
        f = decode_frame(msg, hello)
        weak = None
        if detector is not None:
            assert f.color is not None
            det, weak = detector.split(f.color, 1.0 if weak_conf is None else weak_conf)  # type: ignore[attr-defined]
        else:
            assert f.detections is not None
            det = f.detections
        T = tf.lookup(hello.fixed_frame, hello.camera_frame, f.stamp_ns)
        map_frame(reg, det, f.depth_m, hello.intrinsics, T, f.stamp_ns, weak=weak)
    return reg.landmarks()


def stream(
    url: str,
    src: SimSource,
    hello: dict[str, Any],
    frames: list[dict[str, Any]],
    robot: str = "r1",
    window: int | None = 4,
    api_key: str | None = None,
) -> ClientStats:
    async def go() -> ClientStats:
        async with RobotClient(url, robot, hello, api_key) as client:
            return await stream_frames(client, frames, window=window)

    ensure_map(url, src, api_key)
    return asyncio.run(go())


def cli(db: str, *args: str) -> subprocess.CompletedProcess[str]:
    """``python -m app.cli *args`` in the repository root against database ``db``, output captured."""
    return subprocess.run(
        [sys.executable, "-m", "app.cli", *args], cwd=ROOT, env={**os.environ, "SEMMAP_DATABASE_URL": db},
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip


def wait_until(what: str, check: Callable[[], Any], timeout: float = 60.0, poll: float = 0.1) -> Any:
    """The first truthy ``check()``, polled every ``poll`` s; after ``timeout`` an AssertionError naming ``what``."""
    deadline = time.monotonic() + timeout
    while True:
        got = check()
        if got:
            return got
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(poll)
