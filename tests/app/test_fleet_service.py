"""Several real robot clients on one map of one server: each robot's frames count for its own tracks."""

from __future__ import annotations

import json
import math
import threading
import urllib.request
from pathlib import Path
from typing import Any

import pytest

from app.simrobot import ensure_map, recorded_source
from tests.app.helpers import messages, stream

pytestmark = pytest.mark.slow

ROBOTS = 3


@pytest.fixture(scope="module")
def long_patrol(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Building 1's patrol, 450 frames at 320x240 without colour (the frames carry oracle detections)."""
    from engine.sim.noise import noise_preset
    from engine.sim.robot import RobotConfig
    from engine.sim.run import make_run
    from engine.sim.sequence import record
    from engine.sim.world import generate_world

    out = tmp_path_factory.mktemp("fleet") / "building-1"
    run = make_run(generate_world(1), RobotConfig(width=320, height=240), noise_preset("default"), 1)
    record(run, out, "default", max_frames=450, color=False)
    return out


def _stretches(frames: list[dict[str, Any]], n: int) -> list[list[dict[str, Any]]]:
    """The patrol cut into ``n`` stretches; each stretch's first frame also carries the TF edges of the frame
    before it, so a robot starting there has its pose from its first frame on."""
    size = math.ceil(len(frames) / n)
    out = []
    for k in range(n):
        part = [dict(f) for f in frames[k * size : (k + 1) * size]]
        if k:
            part[0]["tf"] = [*frames[k * size - 1]["tf"], *part[0]["tf"]]
        out.append(part)
    return out


def _landmarks(http: str, name: str) -> list[dict[str, Any]]:
    with urllib.request.urlopen(f"{http}/api/v1/maps/{name}/landmarks", timeout=30) as r:
        out: list[dict[str, Any]] = json.loads(r.read())
    return out


def _centre(lm: dict[str, Any]) -> tuple[float, float]:
    return float(lm["footprint"]["cx"]), float(lm["footprint"]["cy"])


def test_three_robots_at_once_map_what_they_map_one_after_another(
    db_url: str, server_factory: Any, long_patrol: Path
) -> None:
    src, _hello, frames = messages(long_patrol)
    parts = _stretches(frames, ROBOTS)
    server = server_factory(db_url).start()
    for name in ("one-after-another", "all-at-once"):
        ensure_map(server.ws, recorded_source(long_patrol), name=name)

    for k, part in enumerate(parts):
        stats = stream(server.ws, src, src.hello("one-after-another"), part, robot=f"seq{k + 1}")
        assert stats.accepted == len(part) and stats.rejected == 0, stats

    results: dict[int, Any] = {}

    def robot(k: int) -> None:
        try:
            results[k] = stream(server.ws, src, src.hello("all-at-once"), parts[k], robot=f"robot{k + 1}")
        except Exception as exc:  # reported below, with the robot
            results[k] = exc

    threads = [threading.Thread(target=robot, args=(k,)) for k in range(ROBOTS)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=600)
    for k, part in enumerate(parts):
        got = results.get(k)
        assert not isinstance(got, Exception) and got is not None, (k, got)
        assert got.accepted == len(part) and got.rejected == 0, (k, got)

    sequential = _landmarks(server.http, "one-after-another")
    together = _landmarks(server.http, "all-at-once")
    assert len(sequential) >= 5, "the patrol should confirm several landmarks"
    assert len(together) >= 0.9 * len(sequential), (len(together), len(sequential))
    # No duplicates: each landmark of the fleet's map is a distinct landmark of the sequential one.
    unused = list(sequential)
    for lm in together:
        near = [s for s in unused if s["class_name"] == lm["class_name"]
                and math.dist(_centre(s), _centre(lm)) <= 0.3]  # fmt: skip
        assert near, f"{lm['class_name']} at {_centre(lm)} is not on the sequential map (or is a duplicate)"
        unused.remove(min(near, key=lambda s: math.dist(_centre(s), _centre(lm))))
