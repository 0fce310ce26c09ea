"""A bag streamed into a real ``semmap serve`` gives the landmarks the offline replay gives."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest

from app.ros import RosBag, landmark_record, replay_offline, replay_online
from tests.ros.bags import BagSpec, write_sequence_bag

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def server(tmp_path: Path) -> Iterator[str]:
    """``semmap serve`` on loopback with a fresh SQLite database (as tests/app's server_factory starts it)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    env = {**os.environ, "SEMMAP_DATABASE_URL": f"sqlite:///{tmp_path / 'semmap.db'}", "SEMMAP_VIEWER": "0"}
    log = (tmp_path / "server.log").open("ab")
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve", "--host", "127.0.0.1", "--port", str(port)],
        cwd=ROOT,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        deadline = time.monotonic() + 60
        while True:
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError((tmp_path / "server.log").read_text()[-3000:])
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/v1/health", timeout=1) as r:
                    if r.status == 200:
                        break
            except OSError:
                time.sleep(0.1)
        yield f"ws://127.0.0.1:{port}"
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


def test_online_replay_gives_the_offline_landmarks(ros_sequence: Path, tmp_path: Path, server: str) -> None:
    bag_path = write_sequence_bag(ros_sequence, tmp_path / "bag-mcap", BagSpec(storage="mcap", color="compressed"))
    with RosBag(bag_path) as bag:
        offline = [landmark_record(lm) for lm in replay_offline(bag, occupancy=False).landmarks]
    with RosBag(bag_path) as bag:
        summary, online = replay_online(bag, server, "ros-bag", rate=None, window=4)
    assert summary.frames_used == 60
    assert (summary.extra["sent"], summary.extra["accepted"], summary.extra["dropped_by_server"]) == (60, 60, 0)
    assert len(online) == len(offline) >= 4
    keys = ("class_name", "n_observations", "z_min", "z_max")
    for a, b in zip(sorted(online, key=lambda r: r["engine_id"]), offline, strict=True):
        assert a["engine_id"] == b["id"]
        assert {k: a[k] for k in keys} == pytest.approx({k: b[k] for k in keys}, abs=1e-9)
        assert a["footprint"] == pytest.approx(b["footprint"], abs=1e-9)
