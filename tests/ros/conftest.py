"""Recorded simulated patrols with 100 Hz TF, written once per session (320x240, a few dozen frames)."""

from __future__ import annotations

from pathlib import Path

import pytest


def _record(out: Path, noise: str, frames: int) -> Path:
    from engine.sim.noise import noise_preset
    from engine.sim.robot import RobotConfig
    from engine.sim.run import make_run
    from engine.sim.sequence import record
    from engine.sim.world import generate_world

    robot = RobotConfig(width=320, height=240, tf_hz=100.0, tf_per_frame=10)
    run = make_run(generate_world(1), robot, noise_preset(noise), 1)
    return record(run, out, noise, max_frames=frames)


@pytest.fixture(scope="session")
def ros_sequence(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Building 1, default noise (jittered image stamps, drift, SLAM jumps, detector noise), 10 Hz frames.

    Its 60 frames map 3 landmarks: two bins and a bench. A second bench is seen over only 0.42 m of its 1.34 m, and
    benches' 0.8 m minimum length keeps it tentative (it was a fourth landmark before that rule)."""
    return _record(tmp_path_factory.mktemp("rosseq") / "building-1", "default", 60)


@pytest.fixture(scope="session")
def still_sequence(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The same patrol without noise: image stamps on the TF grid, the true pose known exactly."""
    return _record(tmp_path_factory.mktemp("rosseq") / "building-1-none", "none", 40)
