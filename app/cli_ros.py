"""``semmap replay BAG`` and ``semmap ros2 ...``: ROS 2 bags, the live bridge, ROS-native exports."""

from __future__ import annotations

from typing import Any


def add_ros_commands(sub: Any) -> None:
    """Register the ROS 2 commands on the top-level subparsers."""
    _ = sub
