"""A bag streamed into a real ``semmap serve`` gives the landmarks the offline replay gives."""

from __future__ import annotations

import json
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest

from app.client import rest
from app.ros import RosBag, landmark_record, replay_offline, replay_online
from app.simrobot import ensure_map, recorded_source
from engine.occupancy import OccupancyMap
from tests.ros.bags import BagSpec, write_sequence_bag
from tests.ros.helpers import ROOT, same_landmarks, serve


@pytest.fixture
def server(tmp_path: Path) -> Iterator[str]:
    """``semmap serve`` on loopback with a fresh SQLite database (as tests/app's server_factory starts it)."""
    yield from serve(tmp_path)


@pytest.fixture
def model_server(tmp_path: Path) -> Iterator[str]:
    """The same, running the shipped detector on the colour it is sent."""
    yield from serve(tmp_path, SEMMAP_DETECTOR="model")


def test_online_replay_gives_the_offline_landmarks(ros_sequence: Path, tmp_path: Path, server: str) -> None:
    bag_path = write_sequence_bag(ros_sequence, tmp_path / "bag-mcap", BagSpec(storage="mcap", color="compressed"))
    with RosBag(bag_path) as bag:
        result = replay_offline(bag)
    offline = [landmark_record(lm) for lm in result.landmarks]
    with RosBag(bag_path) as bag:
        summary, online = replay_online(bag, server, "ros-bag", rate=None, window=4)
    assert summary.frames_used == 60
    assert (summary.extra["sent"], summary.extra["accepted"], summary.extra["dropped_by_server"]) == (60, 60, 0)
    same_landmarks(online, offline)
    # The server holds the offline replay's occupancy grid for the map, cell for cell.
    assert summary.extra["occupancy_grid"].startswith("stored")
    assert rest(server, "GET", "/api/v1/maps/ros-bag")["has_grid"] is True
    for name in ("map.yaml", "map.pgm"):
        with urllib.request.urlopen(server.replace("ws://", "http://") + f"/api/v1/maps/ros-bag/export/{name}") as r:
            (tmp_path / "served" / name).parent.mkdir(exist_ok=True)
            (tmp_path / "served" / name).write_bytes(r.read())
    served = OccupancyMap.load(tmp_path / "served" / "map.yaml")
    assert result.grid is not None
    written = OccupancyMap.load(result.grid.save(tmp_path / "offline" / "map"))  # what --offline writes
    assert served.data.shape == written.data.shape and (served.data == written.data).all()
    assert served.origin == pytest.approx(written.origin) and served.resolution == written.resolution
    assert written.counts()["occupied"] > 100


@pytest.mark.parametrize("color_format", ["png", "jpeg"])
def test_raw_colour_reaches_the_servers_detector_as_the_offline_replay_sees_it(
    ros_sequence: Path, tmp_path: Path, model_server: str, color_format: str
) -> None:
    """A bag with raw rgb8 colour and no edge detections, mapped by the shipped model offline and by a server
    running it: PNG (the default) gives the server the very pixels, so the same landmarks to 1e-9 m; JPEG gives
    it other pixels, and the test shows the difference is real (other scores)."""
    from app.detector import load
    from app.settings import Settings
    from engine.registration.config import per_class_confirm

    bag_path = write_sequence_bag(ros_sequence, tmp_path / "bag", BagSpec(color="raw", detections=False))
    detector = load("model")
    with RosBag(bag_path) as bag:
        result = replay_offline(
            bag, detector, occupancy=False, config=per_class_confirm(detector.class_confirm),
            weak_conf=Settings().detector_weak_conf,
        )  # fmt: skip
    offline = [landmark_record(lm) for lm in result.landmarks]
    with RosBag(bag_path) as bag:
        summary, online = replay_online(bag, model_server, "raw", rate=None, window=4, color_format=color_format)
    assert summary.extra["accepted"] == 60
    if color_format == "png":
        same_landmarks(online, offline)
    else:
        keys = ("class_name", "n_observations", "z_min", "z_max")
        pairs = zip(sorted(online, key=lambda r: r["engine_id"]), offline, strict=False)
        assert len(online) != len(offline) or any({k: a[k] for k in keys} != {k: b[k] for k in keys} for a, b in pairs)


def test_cli_replay_online_at_the_recorded_rate_then_export_from_the_service(
    ros_sequence: Path, tmp_path: Path, server: str
) -> None:
    bag_path = write_sequence_bag(ros_sequence, tmp_path / "bag", BagSpec(frames=30, color="raw"))
    with RosBag(bag_path) as bag:
        offline = [landmark_record(lm) for lm in replay_offline(bag, occupancy=False).landmarks]
    src = recorded_source(ros_sequence)
    ensure_map(server, src, name="floor-2")  # a map with the building's occupancy grid, for the export
    run = [sys.executable, "-m", "app.cli"]
    t0 = time.monotonic()
    r = subprocess.run(
        [*run, "replay", str(bag_path), "--url", server, "--map", "floor-2", "--json", str(tmp_path / "s.json")],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    wall = time.monotonic() - t0
    assert r.returncode == 0, r.stderr
    s = json.loads((tmp_path / "s.json").read_text())
    assert (s["frames_used"], s["accepted"], s["landmarks"]) == (30, 30, len(offline))
    assert wall > 2.5  # --rate 1.0 (the default): 30 frames at the recorded 10 Hz take about 3 s
    assert "replay [" in r.stderr and "ETA" in r.stderr  # the progress bar
    online = rest(server, "GET", "/api/v1/maps/floor-2/landmarks")
    same_landmarks(online, offline)
    assert s["occupancy_grid"] == "kept the map's own grid"  # an imported map's grid is never replaced
    r = subprocess.run(
        [*run, "export", "ros", "--url", server, "--map", "floor-2", "--out", str(tmp_path / "exp")],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert f"{len(offline)} landmarks exported" in r.stdout
    grid = OccupancyMap.load(tmp_path / "exp" / "map.yaml")
    assert grid.counts() == src.world.occupancy().counts()
    dets = json.loads((tmp_path / "exp" / "detections3d.json").read_text())["message"]["detections"]
    assert sorted(d["results"][0]["hypothesis"]["class_id"] for d in dets) == sorted(r["class_name"] for r in offline)
