"""Bags written from a simulated patrol replay to the same landmarks as mapping the patrol directly."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from app.ros import RosBag, replay_offline
from tests.ros.bags import BagSpec, write_sequence_bag
from tests.ros.helpers import engine_direct


@pytest.fixture(scope="module")
def reference(ros_sequence: Path) -> dict[str, Any]:
    state: dict[str, Any] = engine_direct(ros_sequence).export_state()
    return state


@pytest.mark.parametrize(
    "spec",
    [
        BagSpec(storage="sqlite3", color="raw", depth="16UC1"),
        BagSpec(storage="mcap", color="compressed", depth="32FC1"),
        BagSpec(storage="sqlite3", color="png", depth="compressedDepth"),
        BagSpec(storage="mcap", color="mono8", depth="compressedDepth"),
    ],
    ids=["sqlite3-rgb8-16UC1", "mcap-jpeg-32FC1", "sqlite3-png-compressedDepth", "mcap-mono8-compressedDepth"],
)
def test_bag_replay_gives_the_engine_direct_landmarks(
    ros_sequence: Path, reference: dict[str, Any], tmp_path: Path, spec: BagSpec
) -> None:
    bag_path = write_sequence_bag(ros_sequence, tmp_path / "bag", spec)
    with RosBag(bag_path) as bag:
        assert bag.depth_encoding == ("32FC1" if spec.depth == "32FC1" else "16UC1")
        assert bag.plan.color is not None and bag.plan.detections == "/semmap/detections"
        result = replay_offline(bag, occupancy=False)
    s = result.summary
    assert (s.depth_images, s.frames_used, s.dropped, s.color_without_depth) == (60, 60, {}, 0)
    assert len(reference["landmarks"]) >= 3  # see ros_sequence
    assert s.landmarks == len(reference["landmarks"])
    # The whole registrar state (every landmark, its fused points, counters) is identical, bit for bit.
    assert json.dumps(result.registrar.export_state()) == json.dumps(reference)


def test_static_tf_chain_is_composed_to_the_camera(ros_sequence: Path, tmp_path: Path) -> None:
    """base_link -> camera_link -> optical frame on /tf_static gives the same poses as one edge."""
    one = write_sequence_bag(ros_sequence, tmp_path / "one", BagSpec(frames=12))
    two = write_sequence_bag(ros_sequence, tmp_path / "two", BagSpec(frames=12, static_chain=True))
    with RosBag(one) as a, RosBag(two) as b:
        assert b.static_camera().base == "base_link" and a.static_camera().base == "base_link"
        np.testing.assert_allclose(b.static_camera().T_base_camera, a.static_camera().T_base_camera, atol=1e-12)
        pa = [f.T_map_camera for f in a.frames()]
        pb = [f.T_map_camera for f in b.frames()]
    assert len(pa) == len(pb) == 12
    for Ta, Tb in zip(pa, pb, strict=True):
        assert Ta is not None and Tb is not None
        np.testing.assert_allclose(Tb, Ta, atol=1e-12)
