"""Where the 3D view's landmark labels go on one browser's screen, so that no two overlap.

viser draws a label as a camera-facing billboard whose background box is the text's advance plus 0.2
line heights of padding (viser 1.1.1, ``client/src/label``). The view lays its labels out per browser,
from the camera viser reports for it: each label is projected, the labels are taken in priority order
(the highlighted landmark first), and one whose rectangle would touch a rectangle already placed is left
out. Zooming in spreads the anchors apart and brings the left-out labels back.

Everything is in the canvas's drawing-buffer pixels, the units viser reports the canvas size in. They
are not CSS pixels (a HiDPI screen has two per CSS pixel, and viser lowers the resolution while it renders
slowly), so a label is sized in them too: its em is a fixed share of the canvas height
(:func:`em_px`), drawn as a scene-sized label of the world height that gives that em at its depth
(:func:`scene_height`). Screen-sized labels (a fixed 12 CSS px) could not be laid out exactly without
knowing the browser's pixel ratio, which viser does not send.

Pure numpy: no viser, no service, so the arithmetic is tested on its own and against a real browser's
render (``tests/app/test_viewer_labels.py``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

EM_OF_HEIGHT = 1 / 60
"""A label's em as a share of the canvas height: 13 px on an 800 px canvas."""

MIN_EM_PX = 11.0

CHAR_EM = 0.66
"""Advance per character, in ems: an upper bound for the sans-serif fonts browsers fall back to
(DejaVu Sans, the widest common one, averages about 0.6 em over lower case, digits, ``_`` and ``#``;
Liberation Sans, headless Chromium's on Debian, 0.45)."""

LINE_EM = 1.25
"""Line box (ascent + descent) in ems, an upper bound."""

MARGIN_PX = 6.0
"""Clear space kept between two labels' rectangles at a 12 px em (it scales with the em)."""


@dataclass(frozen=True)
class Camera:
    """A browser's view: ``R`` maps camera to world (OpenCV axes: +z forward, +y down), ``t`` is its
    position (metres), ``fov_y`` its vertical field of view (radians), ``width`` x ``height`` its canvas (px)."""

    R: np.ndarray
    t: np.ndarray
    fov_y: float
    width: int
    height: int

    @classmethod
    def from_wxyz(cls, wxyz: tuple[float, ...] | np.ndarray, position: tuple[float, ...] | np.ndarray,
                  fov_y: float, width: int, height: int) -> Camera:  # fmt: skip
        w, x, y, z = (float(v) for v in wxyz)
        n = math.sqrt(w * w + x * x + y * y + z * z) or 1.0
        w, x, y, z = w / n, x / n, y / n, z / n
        R = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
            ]
        )
        return cls(R, np.asarray(position, dtype=float), float(fov_y), int(width), int(height))

    @property
    def focal_px(self) -> float:
        return (self.height / 2) / math.tan(self.fov_y / 2)

    def project(self, p: tuple[float, float, float]) -> tuple[float, float, float]:
        """Pixel (u right, v down) and depth (metres along the view axis) of a world point."""
        c = self.R.T @ (np.asarray(p, dtype=float) - self.t)
        z = float(c[2])
        if z <= 1e-6:
            return math.nan, math.nan, z
        f = self.focal_px
        return self.width / 2 + f * float(c[0]) / z, self.height / 2 + f * float(c[1]) / z, z


@dataclass(frozen=True)
class Label:
    """A label to place: ``anchor`` is the world point its rectangle's bottom centre sits on."""

    key: str
    text: str
    anchor: tuple[float, float, float]


def em_px(camera: Camera) -> float:
    """The labels' em on this canvas (px)."""
    return max(camera.height * EM_OF_HEIGHT, MIN_EM_PX)


def scene_height(camera: Camera, depth: float, em: float) -> float:
    """The world height (viser's ``font_scene_height``, metres) that draws an em of ``em`` px at ``depth``."""
    return em * depth / camera.focal_px


def label_size(text: str, em: float) -> tuple[float, float]:
    """Upper bounds of a label's on-screen width and height (px) for an em of ``em`` px."""
    line = LINE_EM * em
    pad = 0.2 * line
    return len(text) * CHAR_EM * em + pad, line + pad


Rect = tuple[float, float, float, float]
"""(left, top, right, bottom), canvas px, v down."""


@dataclass(frozen=True)
class Placed:
    """A label kept: its rectangle on the canvas and its depth (metres along the view axis)."""

    rect: Rect
    depth: float


def layout(labels: list[Label], camera: Camera, em: float | None = None) -> dict[str, Placed]:
    """The labels that fit, by key: taken in the given order (put the most important first), each kept
    only if it is in front of the camera, on the canvas, and clear of every rectangle kept before it by
    :data:`MARGIN_PX` (scaled with the em). ``em`` defaults to :func:`em_px`."""
    em = em_px(camera) if em is None else em
    margin = MARGIN_PX * em / 12
    placed: dict[str, Placed] = {}
    for lb in labels:
        u, v, depth = camera.project(lb.anchor)
        if not depth > 0 or not math.isfinite(u):
            continue
        w, h = label_size(lb.text, em)
        r = (u - w / 2, v - h, u + w / 2, v)
        if r[0] < 0 or r[1] < 0 or r[2] > camera.width or r[3] > camera.height:
            continue
        if any(_touch(r, q.rect, margin) for q in placed.values()):
            continue
        placed[lb.key] = Placed(r, depth)
    return placed


def _touch(a: Rect, b: Rect, margin: float) -> bool:
    return a[0] < b[2] + margin and b[0] < a[2] + margin and a[1] < b[3] + margin and b[1] < a[3] + margin


def look_at_matrix(position: tuple[float, float, float], target: tuple[float, float, float]) -> np.ndarray:
    """Camera-to-world rotation (OpenCV axes) of a camera at ``position`` looking at ``target``, world z up."""
    f = np.asarray(target, dtype=float) - np.asarray(position, dtype=float)
    f /= np.linalg.norm(f)
    right = np.cross(f, (0.0, 0.0, 1.0))
    if np.linalg.norm(right) < 1e-9:  # straight down or up: image up is +y
        right = np.array([1.0, 0.0, 0.0]) if f[2] < 0 else np.array([-1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    return np.stack([right, np.cross(f, right), f], axis=1)


def framing(
    cx: float, cy: float, w: float, h: float, fov_y: float, aspect: float, elevation: float = math.radians(55)
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """A camera (position, look-at point; z up) that looks at a ``w`` x ``h`` m floor centred on (cx, cy)
    from the south, ``elevation`` above the horizon, as near as it can with all of the floor in view of a
    canvas of that vertical field of view and aspect (5% of the canvas kept clear at each edge)."""
    height = 1000
    width = max(1, round(height * aspect))
    target = (cx, cy, 0.0)
    corners = [(cx + sx * w / 2, cy + sy * h / 2, 0.0) for sx in (-1, 1) for sy in (-1, 1)]
    d = 0.3 * max(w, h, 1.0)
    for _ in range(200):  # 5% farther each step: the centre is always in view, so the corners come in
        position = (cx, cy - math.cos(elevation) * d, math.sin(elevation) * d)
        cam = Camera(look_at_matrix(position, target), np.asarray(position), fov_y, width, height)
        uv = [cam.project(c) for c in corners]
        if all(z > 0 and 0.05 * width <= u <= 0.95 * width and 0.05 * height <= v <= 0.95 * height for u, v, z in uv):
            break
        d *= 1.05
    return (cx, cy - math.cos(elevation) * d, math.sin(elevation) * d), target
