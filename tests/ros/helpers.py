"""Shared by the ROS tests: the engine-direct reference, a bag's topic roles, a ``semmap serve`` and a comparison."""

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
from typing import Any

import pytest

from app.protocol import decode_frame, pack, parse_hello, parse_tf_edges, unpack
from engine.pipeline import map_frame
from engine.registration import Registrar
from engine.tf import TransformBuffer
from tests.ros.bags import CAMERA_INFO, COLOR_COMPRESSED, DEPTH_COMPRESSED, DETECTIONS, sequence_messages

ROOT = Path(__file__).resolve().parents[2]
"""The repository root (the working directory of the processes the tests start)."""

TOPICS = {"/tf": "tf", "/tf_static": "tf_static", CAMERA_INFO: "camera_info", DEPTH_COMPRESSED: "depth",
          COLOR_COMPRESSED: "color", DETECTIONS: "detections"}  # fmt: skip
"""The bridge core's role for each topic of a bag written with compressed colour and depth."""


def engine_direct(sequence: Path, first: int = 0) -> Registrar:
    """The sequence mapped in-process from its protocol messages (the service's decode path, TF
    looked up at each image stamp) from frame ``first`` on: the reference every replay must reproduce."""
    _, hello_msg, frames = sequence_messages(sequence)
    return map_messages(hello_msg, frames, first)


def map_messages(hello_msg: dict[str, Any], frames: list[dict[str, Any]], first: int = 0) -> Registrar:
    """``hello`` + ``frame`` messages through the service's decode path into a fresh registrar."""
    hello = parse_hello(unpack(pack(hello_msg)))
    tf = TransformBuffer(cache_ns=30_000_000_000)
    tf.add(hello.base_frame, hello.camera_frame, 0, hello.T_base_camera, static=True)
    reg = Registrar()
    for k, raw in enumerate(frames):
        msg = unpack(pack(raw))
        for e in parse_tf_edges(msg.get("tf")):
            tf.add(e.parent, e.child, e.stamp_ns, e.T)
        if k < first:
            continue
        f = decode_frame(msg, hello)
        assert f.detections is not None
        T = tf.lookup(hello.fixed_frame, hello.camera_frame, f.stamp_ns)
        map_frame(reg, f.detections, f.depth_m, hello.intrinsics, T, f.stamp_ns)
    return reg


def serve(tmp_path: Path, **extra: str) -> Iterator[str]:
    """``semmap serve`` on loopback, a fresh SQLite database in ``tmp_path``, env ``extra``: yields its ws URL."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    env = {
        **os.environ, "SEMMAP_DATABASE_URL": f"sqlite:///{tmp_path / 'semmap.db'}", "SEMMAP_VIEWER": "0", **extra
    }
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


def same_landmarks(online: list[dict[str, Any]], offline: list[dict[str, Any]]) -> None:
    """Assert the service's landmark records (``online``) are the offline replay's (``offline``), to 1e-9."""
    assert len(online) == len(offline) >= 1
    keys = ("class_name", "n_observations", "z_min", "z_max")
    for a, b in zip(sorted(online, key=lambda r: r["engine_id"]), offline, strict=True):
        assert a["engine_id"] == b["id"]
        assert {k: a[k] for k in keys} == pytest.approx({k: b[k] for k in keys}, abs=1e-9)
        assert a["footprint"] == pytest.approx(b["footprint"], abs=1e-9)
