"""The DDS bridge on loopback: a recorded bag played over DDS by another process (a camera driver's and a TF
broadcaster's topics, names, types and QoS), bridged into a real ``semmap serve``, gives the offline replay's
landmarks, and a DDS subscriber in this process receives them as a MarkerArray and a Detection3DArray, and the
goal of a query as a PoseStamped. Three processes besides this one, all on 127.0.0.1: Cyclone DDS is configured
for the loopback interface with unicast discovery only, on a domain id no other run on this host holds."""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import random
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any

import pytest

pytest.importorskip("cyclonedds")

from app.client import rest
from app.ros import RosBag, landmark_record, replay_offline
from app.ros._export import DETECTION3D_ARRAY, MARKER_ARRAY, detection3d_array, marker_array
from app.ros._types import to_dict
from app.ros.bridge import goal_pose_fields, query_answer
from app.ros.dds import GOAL_TOPIC, loopback_config, qos, to_idl
from app.simrobot import ensure_map, recorded_source
from tests.ros.bags import BagSpec, write_sequence_bag
from tests.ros.helpers import ROOT, same_landmarks, serve

TIMEOUT = 180.0
"""Every wait below is for a condition; this is how long before it counts as never (a loaded machine is slow)."""


@pytest.fixture
def server(tmp_path: Path) -> Iterator[str]:
    yield from serve(tmp_path)


@pytest.fixture
def domain() -> Iterator[int]:
    """A DDS domain id held (an exclusive lock file) by this run alone among the runs on this host; 0, the ROS 2
    default, is never used."""
    ids = list(range(1, 231))
    random.SystemRandom().shuffle(ids)
    for d in ids:
        with Path(tempfile.gettempdir(), f"semmap-dds-domain-{d}.lock").open("w") as f:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                continue
            try:
                yield d
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)
            return
    pytest.fail("no free DDS domain id")


class Lines:
    """A child's output, read by a thread; :meth:`wait` for a line matching a pattern."""

    def __init__(self, name: str, proc: subprocess.Popen[str]) -> None:
        self.name, self.proc, self.lines, self.eof = name, proc, list[str](), False
        self.cond = threading.Condition()
        assert proc.stdout is not None
        threading.Thread(target=self._read, args=(proc.stdout,), daemon=True).start()

    def _read(self, stream: IO[str]) -> None:
        for line in stream:
            with self.cond:
                self.lines.append(line.rstrip("\n"))
                self.cond.notify_all()
        with self.cond:
            self.eof = True
            self.cond.notify_all()

    def wait(self, pattern: str, ok: Callable[[re.Match[str]], bool] = lambda m: True) -> re.Match[str]:
        deadline = time.monotonic() + TIMEOUT
        with self.cond:
            while True:
                for line in self.lines:
                    m = re.search(pattern, line)
                    if m and ok(m):
                        return m
                left = deadline - time.monotonic()
                if self.eof or left <= 0:
                    break
                self.cond.wait(left)
        pytest.fail(f"{self.name}: no line matching {pattern!r}; its output:\n" + "\n".join(self.lines[-40:]))


def _unstamped(d: Any) -> Any:
    if isinstance(d, dict):
        return {k: {"sec": 0, "nanosec": 0} if k == "stamp" else _unstamped(v) for k, v in d.items()}
    if isinstance(d, list):
        return [_unstamped(v) for v in d]
    return d


@contextlib.contextmanager
def _child(cmd: list[str], env: dict[str, str], **kw: Any) -> Iterator[subprocess.Popen[str]]:
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kw)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(30)


@pytest.mark.slow
def test_a_bag_played_over_dds_maps_through_the_bridge_as_the_offline_replay(
    ros_sequence: Path, tmp_path: Path, server: str, domain: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    from cyclonedds.core import InstanceState, ReadCondition, SampleState, ViewState, WaitSet
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.sub import DataReader
    from cyclonedds.topic import Topic
    from cyclonedds.util import duration

    from app.ros._idl import IDL_TYPES, dds_topic

    # The bag a RealSense-style robot records: rgb8 colour, 16UC1 aligned depth, camera info, /tf at 100 Hz, the
    # camera on /tf_static, edge detections; 60 frames at 10 Hz. The map has the building's grid (for the goal).
    bag = write_sequence_bag(ros_sequence, tmp_path / "bag", BagSpec())
    with RosBag(bag) as b:
        offline = [landmark_record(lm) for lm in replay_offline(b, occupancy=False).landmarks]
    ensure_map(server, recorded_source(ros_sequence), name="dds")

    config = loopback_config()
    monkeypatch.setenv("CYCLONEDDS_URI", config)
    env = {**os.environ, "CYCLONEDDS_URI": config, "ROS_DOMAIN_ID": str(domain), "PYTHONUNBUFFERED": "1"}

    # This process's subscribers, as RViz or a nav stack would subscribe (reliable, transient local).
    dp = DomainParticipant(domain)
    wanted = {MARKER_ARRAY: "/semmap/landmarks/markers", DETECTION3D_ARRAY: "/semmap/landmarks/detections",
              "geometry_msgs/msg/PoseStamped": GOAL_TOPIC}  # fmt: skip
    readers = {
        t: DataReader(dp, Topic(dp, dds_topic(name), IDL_TYPES[t]), qos=qos("latched", 1)) for t, name in wanted.items()
    }
    received: dict[str, list[Any]] = {t: [] for t in readers}
    waitset = WaitSet(dp)
    for r in readers.values():
        waitset.attach(ReadCondition(r, SampleState.Any | ViewState.Any | InstanceState.Any))

    summary_path = tmp_path / "bridge.json"
    bridge_cmd = [
        sys.executable, "-m", "app.cli", "ros2", "dds-bridge", "--url", server, "--map", "dds",
        "--detections-topic", "/semmap/detections", "--goal-query", "nearest bin",
        # no frame may be dropped for the comparison: deep reader histories and queue on a loaded machine
        "--history", "200", "--queue", "200", "--publish-period", "0.5", "--status-period", "0.2",
        "--json", str(summary_path),
    ]  # fmt: skip
    player_cmd = [sys.executable, "-m", "tests.ros.dds_player", str(bag), "--domain", str(domain)]
    t0 = time.monotonic()
    with _child(bridge_cmd, env) as bridge_proc, _child(player_cmd, env, stdin=subprocess.PIPE) as player_proc:
        bridge, player = Lines("bridge", bridge_proc), Lines("player", player_proc)
        n_topics = int(player.wait(r"^matched (\d+)").group(1))
        assert n_topics == 6  # colour, depth, camera_info, /tf, /tf_static, detections
        bridge.wait(r"(\d+) publishers matched", lambda m: int(m.group(1)) == n_topics)  # both ways discovered
        assert player_proc.stdin is not None
        player_proc.stdin.write("go\n")
        player_proc.stdin.flush()
        played = int(player.wait(r"^played (\d+)").group(1))
        assert player_proc.wait(TIMEOUT) == 0
        bridge.wait(r"(\d+) depth images", lambda m: int(m.group(1)) == 60)
        bridge_proc.send_signal(signal.SIGINT)  # sends the frames still waiting for TF, then says bye
        assert bridge_proc.wait(TIMEOUT) == 0, "\n".join(bridge.lines[-40:])
    wall = time.monotonic() - t0

    s = json.loads(summary_path.read_text())
    assert (s["depth_images"], s["frames_posed"], s["sent"], s["accepted"]) == (60, 60, 60, 60), s
    assert (s["dropped_on_robot"], s["dropped_by_server"], s["waiting_for_camera"], s["unusable_messages"]) == (0,) * 4
    online = rest(server, "GET", "/api/v1/maps/dds/landmarks")
    same_landmarks(online, offline)

    # What the subscriber got last: the final landmarks as the export functions make them, and the query's goal.
    answer = goal_pose_fields(query_answer(server, "dds", "nearest bin", "ros2-bridge", None))
    assert answer is not None and s["goal"] == answer
    expected = {
        MARKER_ARRAY: to_dict(to_idl(MARKER_ARRAY, marker_array(online, "map", 0, clear=True))),
        DETECTION3D_ARRAY: to_dict(to_idl(DETECTION3D_ARRAY, detection3d_array(online, "map", 0))),
        "geometry_msgs/msg/PoseStamped": to_dict(to_idl("geometry_msgs/msg/PoseStamped", answer)),
    }
    deadline = time.monotonic() + TIMEOUT
    while not all(received[t] and _unstamped(received[t][-1]) == expected[t] for t in readers):
        if time.monotonic() > deadline:
            pytest.fail(f"last samples {[(t, v[-1] if v else None) for t, v in received.items()]}")
        waitset.wait(duration(seconds=1))
        for t, r in readers.items():
            received[t] += [to_dict(x) for x in r.take(N=100) if hasattr(x, "__dataclass_fields__")]
    cubes = [m for m in received[MARKER_ARRAY][-1]["markers"] if m["ns"] == "semmap_landmarks"]
    assert len(cubes) == len(offline) >= 3
    print(f"\n{played} messages played over DDS, {s['accepted']} frames accepted, {len(offline)} landmarks equal "
          f"to the offline replay's, {s['markers_published']} MarkerArrays published, {wall:.1f} s")  # fmt: skip
