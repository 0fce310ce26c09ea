"""The 3D view's label layout: projection with a browser's camera, and no two labels closer than the margin."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from app.viewer_layout import (
    MARGIN_PX,
    Camera,
    Label,
    Placed,
    em_px,
    framing,
    label_size,
    layout,
    look_at_matrix,
    scene_height,
)


def _looking_down(x: float, y: float, height: float, width: int = 1200, px: int = 800) -> Camera:
    """A camera above (x, y) looking straight down, image up towards +y."""
    R = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])  # columns: camera x, y, z in the world
    return Camera(R, np.array([x, y, height]), math.radians(50), width, px)


def _apart(placed: dict[str, Placed]) -> bool:
    for a, b in itertools.combinations([p.rect for p in placed.values()], 2):
        if a[0] < b[2] + MARGIN_PX and b[0] < a[2] + MARGIN_PX and a[1] < b[3] + MARGIN_PX and b[1] < a[3] + MARGIN_PX:
            return False
    return True


def test_projection_matches_a_pinhole_camera() -> None:
    cam = _looking_down(0.0, 0.0, 10.0)
    u, v, depth = cam.project((0.0, 0.0, 0.0))
    assert (u, v, depth) == pytest.approx((600.0, 400.0, 10.0))
    u, v, _ = cam.project((1.0, 1.0, 0.0))  # +x right, +y up on the image
    f = 400 / math.tan(math.radians(25))
    assert (u, v) == pytest.approx((600 + f / 10, 400 - f / 10))
    assert math.isnan(cam.project((0.0, 0.0, 20.0))[0])  # behind the camera


def test_quaternion_camera_is_the_matrix_camera() -> None:
    # 180 degrees about x: the matrix of _looking_down
    cam = Camera.from_wxyz((0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 10.0), math.radians(50), 1200, 800)
    assert pytest.approx(_looking_down(0, 0, 10).R) == cam.R


def test_labels_at_one_spot_show_one_and_zooming_in_brings_the_others_back() -> None:
    labels = [Label(str(i), f"rubbish_bin #{i}", (0.1 * i, 0.0, 1.0)) for i in range(5)]
    far = layout(labels, _looking_down(0.0, 0.0, 30.0))
    assert list(far) == ["0"], "only the first of labels stacked on one spot fits"
    near = layout(labels, _looking_down(0.2, 0.0, 1.2))
    assert len(near) > 1 and _apart(near)


def test_order_is_priority_and_every_kept_label_is_on_the_canvas() -> None:
    rng = np.random.default_rng(3)
    labels = [Label(str(i), f"fire_extinguisher #{i}", (*rng.uniform(-15, 15, 2), 1.0)) for i in range(200)]
    cam = _looking_down(0.0, 0.0, 25.0)
    placed = layout(labels, cam)
    assert 5 < len(placed) < 200 and _apart(placed)
    rects = [p.rect for p in placed.values()]
    assert all(r[0] >= 0 and r[2] <= cam.width and r[1] >= 0 and r[3] <= cam.height for r in rects)
    first = labels[150]
    assert "150" in layout([first, *labels], cam), "the label put first is always placed"


def test_size_grows_with_text_and_em_and_the_em_with_the_canvas() -> None:
    w1, h1 = label_size("door #1", 12)
    w2, h2 = label_size("fire_hydrant_cabinet #1234", 12)
    assert w2 > w1 and h1 == h2
    assert label_size("door #1", 24)[0] == pytest.approx(2 * w1)
    # A HiDPI canvas (twice the pixels for the same view) gets twice the em: the same layout, in its pixels.
    cam, hidpi = _looking_down(0, 0, 20), _looking_down(0, 0, 20, width=2400, px=1600)
    assert em_px(hidpi) == pytest.approx(2 * em_px(cam))
    labels = [Label(str(i), f"bench #{i}", (1.5 * i - 10, 0.3 * i - 3, 0.5)) for i in range(14)]
    assert layout(labels, cam).keys() == layout(labels, hidpi).keys()


def test_scene_height_draws_the_em_at_its_depth() -> None:
    cam = _looking_down(0, 0, 10)
    h = scene_height(cam, 8.0, 13.0)  # metres
    assert h * cam.focal_px / 8.0 == pytest.approx(13.0)


@pytest.mark.parametrize("aspect", [0.6, 1.0, 1.5, 2.4])
def test_framing_shows_the_whole_floor_and_fills_the_canvas(aspect: float) -> None:
    w, h, fov = 42.0, 11.0, math.radians(75)
    position, target = framing(21.0, 5.5, w, h, fov, aspect)
    cam = Camera(look_at_matrix(position, target), np.asarray(position), fov, round(800 * aspect), 800)
    corners = [cam.project((21.0 + sx * w / 2, 5.5 + sy * h / 2, 0.0)) for sx in (-1, 1) for sy in (-1, 1)]
    us, vs = [c[0] for c in corners], [c[1] for c in corners]
    assert min(us) >= 0 and max(us) <= cam.width and min(vs) >= 0 and max(vs) <= cam.height
    assert (max(us) - min(us)) / cam.width > 0.75 or (max(vs) - min(vs)) / cam.height > 0.5, (
        "the floor is lost in the view"
    )
    assert cam.project(target)[:2] == pytest.approx((cam.width / 2, cam.height / 2))
