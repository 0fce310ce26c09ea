from __future__ import annotations

import math

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from engine import Footprint


@given(st.floats(0.2, 3.0), st.floats(0.05, 1.0), st.floats(-math.pi, math.pi), st.floats(-10, 10), st.floats(-10, 10))
def test_min_area_rectangle_recovers_a_sampled_rectangle(a: float, b: float, yaw: float, cx: float, cy: float) -> None:
    truth = Footprint(cx, cy, max(a, b), min(a, b), yaw)
    rng = np.random.default_rng(0)
    inside = rng.uniform(-0.5, 0.5, (400, 2)) * [truth.length, truth.width]
    pts = np.concatenate([inside, truth.corners() - truth.centre @ np.eye(2) * 0])  # corners included
    c, s = math.cos(yaw), math.sin(yaw)
    pts[:400] = inside @ np.array([[c, s], [-s, c]]) + [cx, cy]
    fp = Footprint.from_points_xy(pts)
    assert abs(fp.length - truth.length) < 1e-3 and abs(fp.width - truth.width) < 1e-3
    assert fp.length >= fp.width and -math.pi / 2 < fp.yaw <= math.pi / 2
    assert fp.iou(truth) > 0.99


def test_iou_of_disjoint_and_nested_rectangles() -> None:
    a = Footprint(0, 0, 1.0, 1.0, 0.0)
    assert a.iou(Footprint(5, 5, 1, 1, 0)) == 0.0
    inner = Footprint(0, 0, 0.5, 0.5, 0.3)
    assert math.isclose(a.iou(inner), 0.25, rel_tol=1e-4)
    assert math.isclose(a.io_min(inner), 1.0, rel_tol=1e-4)
    assert a.contains([[0.4, 0.4], [0.6, 0.0]]).tolist() == [True, False]
