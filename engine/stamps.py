"""Stamps: integer nanoseconds inside the engine; ROS ``{sec, nanosec}`` or float seconds at the edge."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from engine.errors import InputError

NS_PER_S = 1_000_000_000


def to_ns(stamp: int | float | Mapping[str, Any]) -> int:
    """Integer nanoseconds from int ns, float seconds, or a ``builtin_interfaces/Time`` dict.

    An ``int`` is taken as nanoseconds, a ``float`` as seconds.
    """
    if isinstance(stamp, bool):
        raise InputError(f"stamp: expected int ns, float s or {{sec, nanosec}}, got {stamp!r}")
    if isinstance(stamp, int):
        return stamp
    if isinstance(stamp, float):
        if not math.isfinite(stamp):
            raise InputError(f"stamp: not finite: {stamp}")
        return round(stamp * NS_PER_S)
    if isinstance(stamp, Mapping):
        try:
            sec = int(stamp["sec"])
            nsec = int(stamp.get("nanosec", stamp.get("nsec", 0)))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"stamp: expected {{sec, nanosec}}, got {dict(stamp)!r}") from exc
        if not 0 <= nsec < NS_PER_S:
            raise InputError(f"stamp: nanosec must be in [0, 1e9), got {nsec}")
        return sec * NS_PER_S + nsec
    raise InputError(f"stamp: expected int ns, float s or {{sec, nanosec}}, got {type(stamp).__name__}")


def to_seconds(stamp_ns: int) -> float:
    """Float seconds of an integer-nanosecond stamp (for display and messages)."""
    return stamp_ns / NS_PER_S


def to_ros_time(stamp_ns: int) -> dict[str, int]:
    """``builtin_interfaces/Time``-shaped dict of an integer-nanosecond stamp."""
    sec, nsec = divmod(stamp_ns, NS_PER_S)
    return {"sec": sec, "nanosec": nsec}
