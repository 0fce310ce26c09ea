"""The service running the shipped MS-YOLO itself (SEMMAP_DETECTOR=model): robots send colour and depth only."""

from __future__ import annotations

import json
import urllib.request
from pathlib import Path
from typing import Any

import pytest

from app.detector import load
from app.settings import Settings
from app.simrobot import frame_messages, recorded_source
from engine.detect.onnx_detector import default_model
from engine.registration.config import per_class_confirm
from tests.app.helpers import offline_landmarks, stream

pytestmark = pytest.mark.slow


def test_server_side_detection_maps_what_the_engine_maps_offline(
    server_factory: Any, sequence_dir: Path, tmp_path: Path
) -> None:
    src = recorded_source(sequence_dir)
    hello = src.hello()
    frames = list(frame_messages(src, detections=False))
    assert len(frames) == 160
    assert all(f.get("detections") is None for f in frames)
    detect = load("model", threads=1)  # the shipped model with its tuned per-class thresholds and rules
    assert detect.class_confirm, "the shipped model carries its tuned registrar rules (semmap model set-confirm)"
    weak_conf = Settings().detector_weak_conf  # the server's default: weak evidence from 0.2
    assert 0 < weak_conf < 1
    expected = offline_landmarks(
        hello,
        frames,
        detector=detect,
        config=per_class_confirm(detect.class_confirm),
        grid=src.world.occupancy(),
        weak_conf=weak_conf,
    )
    assert expected, "the shipped model should confirm at least one landmark on the recorded patrol"

    server = server_factory(f"sqlite:///{tmp_path / 'semmap.db'}", SEMMAP_DETECTOR="model").start()
    stats = stream(server.ws, src, hello, frames)
    assert stats.accepted == len(frames) and stats.rejected == 0, stats
    with urllib.request.urlopen(f"{server.http}/api/v1/maps/{src.map_name}/landmarks", timeout=30) as r:
        served = json.loads(r.read())
    assert [(lm["engine_id"], lm["class_name"]) for lm in served] == [(lm.id, lm.class_name) for lm in expected]
    for got, want in zip(served, expected, strict=True):
        assert got["footprint"]["cx"] == pytest.approx(want.footprint.cx, abs=1e-6)
        assert got["footprint"]["cy"] == pytest.approx(want.footprint.cy, abs=1e-6)
        assert got["n_observations"] == want.n_observations
    door_conf = detect.model.threshold("door")  # the shipped file's tuned thresholds and rules reach the server
    shipped = default_model().name  # INT8, or FP32 on a CPU without VNNI
    assert shipped in server.log() and f"door {door_conf:g}" in server.log()
    (cls, (n, m)), *_ = detect.class_confirm.items()
    assert f"tuned confirmation rules, {cls} {n}/{m}" in server.log()


def test_frames_detected_at_once_are_registered_and_acked_in_order(
    server_factory: Any, sequence_dir: Path, tmp_path: Path
) -> None:
    """The server detects several of a robot's frames at once (SEMMAP_DETECT_WORKERS) and registers them in frame
    order: with three workers and eight frames in flight, every ack comes in sequence order and the map equals the
    one-worker server's, landmark for landmark."""
    import asyncio

    from app.client import RobotClient, stream_frames
    from app.protocol import Ack, AckStatus
    from app.simrobot import ensure_map

    src = recorded_source(sequence_dir)
    hello = src.hello()
    frames = list(frame_messages(src, detections=False))
    maps: dict[str, list[tuple[int, str, float, float, int]]] = {}
    for workers in ("1", "3"):
        server = server_factory(
            f"sqlite:///{tmp_path / f'w{workers}.db'}", SEMMAP_DETECTOR="model", SEMMAP_DETECT_WORKERS=workers
        ).start()
        acks: list[Ack] = []

        async def go(url: str = server.ws, into: list[Ack] = acks) -> Any:
            async with RobotClient(url, "r1", hello, on_ack=into.append) as client:
                return await stream_frames(client, frames, window=8)

        ensure_map(server.ws, src)
        stats = asyncio.run(go())
        assert stats.accepted == len(frames) and stats.rejected == 0, stats
        seqs = [a.seq for a in acks if a.status is AckStatus.ACCEPTED]
        assert seqs == sorted(seqs) == [f["seq"] for f in frames]
        with urllib.request.urlopen(f"{server.http}/api/v1/maps/{src.map_name}/landmarks", timeout=30) as r:
            served = json.loads(r.read())
        maps[workers] = [(lm["engine_id"], lm["class_name"], round(lm["footprint"]["cx"], 6),
                          round(lm["footprint"]["cy"], 6), lm["n_observations"]) for lm in served]  # fmt: skip
        server.stop()
    assert maps["1"] and maps["3"] == maps["1"]
