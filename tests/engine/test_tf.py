from __future__ import annotations

import numpy as np
import pytest

from engine import ExtrapolationError, FramesNotConnectedError, InputError, TransformBuffer, TransformError
from engine.transforms import transform_from_xyz_rpy


def _buffer() -> TransformBuffer:
    buf = TransformBuffer()
    buf.add("map", "odom", 0, transform_from_xyz_rpy(1.0, 0, 0, 0, 0, 0), static=True)
    buf.add("odom", "base_link", 1_000_000_000, transform_from_xyz_rpy(0.0, 0, 0, 0, 0, 0))
    buf.add("odom", "base_link", 2_000_000_000, transform_from_xyz_rpy(2.0, 0, 0, 0, 0, 1.0))
    buf.add("base_link", "camera_optical", 0, transform_from_xyz_rpy(0.1, 0, 1.0, 0, 0, 0), static=True)
    return buf


def test_chain_is_composed_and_interpolated_at_the_stamp() -> None:
    T = _buffer().lookup("map", "camera_optical", 1_500_000_000)
    expected = (
        transform_from_xyz_rpy(1.0, 0, 0, 0, 0, 0)
        @ transform_from_xyz_rpy(1.0, 0, 0, 0, 0, 0.5)
        @ transform_from_xyz_rpy(0.1, 0, 1.0, 0, 0, 0)
    )
    np.testing.assert_allclose(T, expected, atol=1e-9)


def test_lookup_in_the_other_direction_is_the_inverse() -> None:
    buf = _buffer()
    a = buf.lookup("map", "camera_optical", 1_200_000_000)
    b = buf.lookup("camera_optical", "map", 1_200_000_000)
    np.testing.assert_allclose(a @ b, np.eye(4), atol=1e-9)


def test_stamp_outside_window_says_the_available_range() -> None:
    with pytest.raises(ExtrapolationError, match=r"outside the buffered window \[1\.0+, 2\.0+\]"):
        _buffer().lookup("map", "camera_optical", 2_500_000_000)


def test_unconnected_frames_are_named() -> None:
    buf = _buffer()
    buf.add("world", "elevator", 0, np.eye(4), static=True)
    with pytest.raises(FramesNotConnectedError, match="not connected"):
        buf.lookup("map", "elevator", 1_500_000_000)
    with pytest.raises(FramesNotConnectedError, match=r"unknown.*known frames"):
        buf.lookup("map", "lidar", 1_500_000_000)


def test_second_parent_and_bad_transform_are_refused() -> None:
    buf = _buffer()
    with pytest.raises(InputError, match="already has parent"):
        buf.add("map", "base_link", 1_000_000_000, np.eye(4))
    with pytest.raises(TransformError):
        buf.add("odom", "base_link", 3_000_000_000, np.full((4, 4), np.nan))


def _state(buf: TransformBuffer) -> list[tuple[str, str, bool, list[int]]]:
    return sorted((child, e.parent, e.static, list(e.stamps)) for child, e in buf._edges.items())


@pytest.mark.parametrize(
    ("parent", "child"),
    [("camera_optical", "map"), ("base_link", "map"), ("odom", "map")],
)
def test_an_edge_that_would_close_a_cycle_is_refused_and_changes_nothing(parent: str, child: str) -> None:
    buf = _buffer()
    before = _state(buf)
    with pytest.raises(InputError, match=f"would close a cycle: {child!r} is already an ancestor of {parent!r}"):
        buf.add(parent, child, 1_500_000_000, np.eye(4))
    assert _state(buf) == before
    assert buf.can_transform("map", "camera_optical", 1_500_000_000)


def test_refused_edges_leave_the_buffer_as_it_was() -> None:
    buf = _buffer()
    before = _state(buf)
    for args in (("odom", "odom", 1_500_000_000), ("", "x", 1), ("map", "base_link", 1_500_000_000)):
        with pytest.raises(InputError):
            buf.add(*args, np.eye(4))
    with pytest.raises(InputError, match="is static; cannot add a dynamic sample"):
        buf.add("map", "odom", 5, np.eye(4))
    assert _state(buf) == before


def test_add_all_adds_every_edge_or_none() -> None:
    buf = _buffer()
    before = _state(buf)
    good = ("odom", "base_link", 3_000_000_000, np.eye(4))
    # The second edge is fine on its own; with the first before it, it closes a cycle.
    with pytest.raises(InputError, match="would close a cycle"):
        buf.add_all([good, ("camera_optical", "lidar", 5, np.eye(4)), ("lidar", "map", 5, np.eye(4))])
    with pytest.raises(InputError, match="refusing second parent 'lidar'"):
        buf.add_all([("camera_optical", "lidar", 5, np.eye(4)), ("lidar", "base_link", 5, np.eye(4))])
    with pytest.raises(TransformError):
        buf.add_all([good, ("odom", "base_link", 4_000_000_000, np.full((4, 4), np.nan))])
    assert _state(buf) == before
    buf.add_all([good, ("camera_optical", "lidar", 5, np.eye(4)), ("lidar", "sonar", 5, np.eye(4))])
    assert buf.frames == ["base_link", "camera_optical", "lidar", "map", "odom", "sonar"]
    assert buf.can_transform("map", "base_link", 2_500_000_000)


def test_old_samples_are_pruned_beyond_the_cache() -> None:
    buf = TransformBuffer(cache_ns=1_000_000_000)
    for k in range(50):
        buf.add("odom", "base_link", k * 100_000_000, transform_from_xyz_rpy(0.1 * k, 0, 0, 0, 0, 0))
    assert buf.can_transform("odom", "base_link", 4_500_000_000)
    assert not buf.can_transform("odom", "base_link", 1_000_000_000)
