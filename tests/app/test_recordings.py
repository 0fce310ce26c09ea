"""Recordings: the service keeps a robot's mapped frames as MCAP bags in chunks, within a disk limit, and
`semmap model autolabel` labels them."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.client import rest
from app.recorder import disk_usage, enforce_limit, wanted
from tests.app.helpers import cli, messages, stream


def test_what_is_recorded() -> None:
    assert not wanted("off", "ward-3", "r1") and not wanted("", "ward-3", "r1")
    assert wanted("all", "ward-3", "r1") and wanted("ward-3", "ward-3", "r1") and wanted("x, r1", "ward-3", "r1")
    assert not wanted("ward-2,r2", "ward-3", "r1")


def test_the_oldest_closed_chunks_go_first(tmp_path: Path) -> None:
    chunks = []
    for k in range(4):
        c = tmp_path / "map" / f"r1-session{k // 2}" / f"chunk-{k:05d}"
        c.mkdir(parents=True)
        (c / "data.mcap").write_bytes(b"x" * 1000)
        (c / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
        os.utime(c / "metadata.yaml", (1000 + k, 1000 + k))
        chunks.append(c)
    gone = enforce_limit(tmp_path, 2500, keep=[chunks[0]])
    assert gone == [chunks[1], chunks[2]]  # the oldest is kept (still open), the next two go
    assert chunks[0].is_dir() and chunks[3].is_dir() and disk_usage(tmp_path) <= 2500
    assert enforce_limit(tmp_path, 10**6) == []


def test_a_recording_goes_on_past_its_disk_limit(tmp_path: Path) -> None:
    """Chunks deleted for space never stop the recording: the next chunk is numbered on, not over a live one."""
    from app.recorder import Recorder
    from engine.camera import CameraIntrinsics

    K = CameraIntrinsics.from_fov(64, 48, 1.0)
    depth = np.full((48, 64), 2.0, np.float32)
    color = np.full((48, 64, 3), 120, np.uint8)
    rec = Recorder(tmp_path, "ward 3", "r1", 7, K.to_camera_info(), np.eye(4), ("map", "base_link", "cam"),
                   max_bytes=80_000, chunk_frames=2)  # fmt: skip
    for k in range(10):
        rec.add(k * 100_000_000, depth, color, np.eye(4))
    rec.close()
    assert (rec.written, rec.dropped) == (10, 0)
    names = sorted(p.name for p in (tmp_path / "ward_3" / "r1-session7").iterdir())
    assert names == ["chunk-00003", "chunk-00004", "chunk-00005"], names  # 25.6 kB each: the oldest two went
    assert disk_usage(tmp_path) <= 80_000


@pytest.mark.slow
def test_the_service_records_and_the_recording_labels(server_factory: Any, sequence_dir: Path, tmp_path: Path) -> None:
    record = tmp_path / "recordings"
    db = f"sqlite:///{tmp_path / 'semmap.db'}"
    server = server_factory(
        db, SEMMAP_RECORD="all", SEMMAP_RECORD_DIR=str(record), SEMMAP_RECORD_CHUNK_FRAMES="50"
    ).start()
    src, hello, frames = messages(sequence_dir)
    stats = stream(server.ws, src, hello, frames)
    assert stats.accepted == len(frames) == 160
    name = src.map_name
    for lm in rest(server.http, "GET", f"/api/v1/maps/{name}/landmarks"):
        rest(server.http, "PATCH", f"/api/v1/landmarks/{lm['id']}", body={"verified": True})
    session = record / name / "r1-session1"

    def chunks() -> list[Path]:
        return sorted(p.parent for p in session.glob("chunk-*/metadata.yaml"))

    deadline = time.monotonic() + 120  # the last chunk closes when the robot's stream does
    server.stop()
    while len(chunks()) < 4 and time.monotonic() < deadline:
        time.sleep(0.2)
    assert [c.name for c in chunks()] == ["chunk-00001", "chunk-00002", "chunk-00003", "chunk-00004"]

    out = tmp_path / "labels"
    args = ("--every", "2", "--min-pixels", "40", "--json", str(tmp_path / "s.json"))
    r = cli(db, "model", "autolabel", "--map", name, "--recording", str(session), "--out", str(out), *args)
    assert r.returncode == 0, r.stderr
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["images"] == {"train": 64, "val": 16}, summary
    # Labelled from the recording as from the robot's own sequence: the same instances.
    direct = tmp_path / "direct"
    r = cli(db, "model", "autolabel", "--map", name, "--recording", str(sequence_dir), "--out", str(direct), *args)
    assert r.returncode == 0, r.stderr
    want = json.loads((tmp_path / "s.json").read_text())["instances"]
    got = summary["instances"]
    assert sum(got.values()) >= 20 and all(abs(got[c] - want[c]) <= max(2, 0.1 * want[c]) for c in want), (got, want)
    # Depth survives the recording exactly (16UC1 millimetres), colour as JPEG.
    from app.autolabel import open_recording

    n, recorded = open_recording(session)
    first = next(recorded)
    raw = np.load(sequence_dir / "frames" / "000000.npz")
    assert n == 160 and np.array_equal(np.round(first.depth_m * 1000).astype(np.uint16), raw["depth_mm"])
    assert np.abs(first.color.astype(int) - raw["color"].astype(int)).mean() < 6
