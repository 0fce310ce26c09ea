"""The 3D view in a real browser (Playwright + Debian's Chromium): a building's labels never overlap on the
screen, zooming in brings left-out labels back, and a selected landmark is outlined and labelled first.

The check is a pixel test: the canvas is captured with labels on and with labels off, and every pixel that
differs must lie inside one of the rectangles the view placed for that browser, rectangles that are apart
from each other. So what viser drew, not only what the layout computed, is what is checked."""

from __future__ import annotations

import contextlib
import itertools
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from app.db.models import LandmarkRow
from app.db.store import import_map_grid
from app.service import Service
from app.settings import Settings
from app.viewer import Viewer
from engine.classes import CLASSES
from engine.sim.world import generate_world
from tests.app.conftest import ROOT, free_port
from tests.app.helpers import wait_until

pytestmark = pytest.mark.slow

ARTIFACTS = ROOT / "out" / "test-artifacts"
Rect = tuple[float, float, float, float]


def _wait(what: str, check: Callable[[], Any]) -> Any:
    return wait_until(what, check, timeout=120.0)


@pytest.fixture
def building(tmp_path: Path) -> Iterator[tuple[Viewer, dict[int, tuple[str, float, float]]]]:
    """Building 5's grid and its objects as confirmed landmarks, drawn by a running 3D view."""
    svc = Service(Settings(database_url=f"sqlite:///{tmp_path / 'semmap.db'}", viewer=False))
    world = generate_world(5)
    ids: dict[int, tuple[str, float, float]] = {}
    with svc.sessions.begin() as db:
        m = import_map_grid(db, "building-5", world.occupancy())
        db.flush()
        rows = []
        for o in world.ground_truth():
            if o.class_name not in CLASSES:
                continue
            f = o.footprint
            rows.append(LandmarkRow(
                map_id=m.id, engine_id=o.id, class_name=o.class_name, detected_class=o.class_name, state="confirmed",
                cx=f.cx, cy=f.cy, length=f.length, width=f.width, yaw=f.yaw, z_min=o.z_min, z_max=o.z_max,
                confidence=0.9, first_seen_ns=1, last_seen_ns=2, points=b"", weights=b"", logodds=2.0,
            ))  # fmt: skip
        db.add_all(rows)
        db.flush()
        ids = {r.id: (r.class_name, r.cx, r.cy) for r in rows}
    viewer = Viewer(svc, "127.0.0.1", free_port(), rate_hz=4.0)
    try:
        yield viewer, ids
    finally:
        viewer.close()
        svc.close()


def _client(viewer: Viewer) -> tuple[int, Any]:
    return _wait("the browser to connect", lambda: next(iter(viewer.server.get_clients().items()), None))


def _canvas_shot(page: Any) -> np.ndarray:
    """The page as BGR pixels, captured when two captures in a row agree (the render has settled)."""
    last = None
    for _ in range(200):
        img = cv2.imdecode(np.frombuffer(page.screenshot(), np.uint8), cv2.IMREAD_COLOR)
        if last is not None and np.array_equal(img, last):
            return img
        last = img
        time.sleep(0.2)
    raise AssertionError("the 3D view never settled")


def _covered(page: Any, shape: tuple[int, ...], step: int = 4) -> np.ndarray:
    """Where the page shows something else over the canvas (viser's control panel, a notice): a hit test
    every ``step`` px, each hit widened to its cell."""
    h, w = shape[:2]
    hits = page.evaluate(
        """([w, h, step]) => { const out = [];
             for (let y = 0; y < h; y += step) for (let x = 0; x < w; x += step)
               out.push(document.elementFromPoint(x, y)?.tagName === "CANVAS" ? 0 : 1);
             return out; }""",
        [w, h, step],
    )
    grid = np.asarray(hits, dtype=np.uint8).reshape(-(-h // step), -(-w // step))
    big = np.kron(grid, np.ones((step, step), np.uint8))[:h, :w]
    return cv2.dilate(big, np.ones((2 * step + 1, 2 * step + 1), np.uint8)).astype(bool)


def _labels_shown(viewer: Viewer, cid: int, on: bool) -> dict[str, Rect]:
    """Labels on or off (the "Show labels" checkbox), once this browser's layout reflects it."""
    viewer.gui_labels.value = on
    viewer._labels_dirty.set()
    return _wait(
        f"labels {'on' if on else 'off'}",
        lambda: (lay := viewer.label_layouts.get(cid)) is not None and bool(lay) == on and [lay],
    )[0]


def _check_drawn_labels(page: Any, viewer: Viewer, cid: int, name: str) -> dict[str, Rect]:
    """Labels on, off, on again: every pixel they change lies in a rectangle placed for this browser, each
    placed rectangle not under the page's overlays holds drawn pixels, and the rectangles are apart. The cycle
    repeats until both renders with labels agree (the scene and the layout were still)."""

    def cycle() -> tuple[dict[str, Rect], np.ndarray, np.ndarray] | None:
        placed = dict(_labels_shown(viewer, cid, True))
        on = _canvas_shot(page)
        _labels_shown(viewer, cid, False)
        off = _canvas_shot(page)
        again = _labels_shown(viewer, cid, True)
        # The browser may not have drawn a change yet when a capture settles: a cycle whose render without
        # labels equals the one with them, or whose two renders with labels differ, is done again.
        if np.array_equal(off, on) or again != placed or not np.array_equal(_canvas_shot(page), on):
            return None
        return placed, on, off

    in_canvas_px, on, off = _wait("two identical renders with labels", cycle)
    # The layout is in the canvas's drawing-buffer pixels; the screenshot in the page's.
    box = page.locator("canvas").first.bounding_box()
    cw, ch = viewer.label_canvas[cid]
    sx, sy = box["width"] / cw, box["height"] / ch
    placed = {k: (r[0] * sx, r[1] * sy, r[2] * sx, r[3] * sy) for k, r in in_canvas_px.items()}
    cv2.imwrite(str(ARTIFACTS / f"viewer-3d-{name}.png"), on)  # the README's picture of the 3D view
    overlay = on.copy()
    for r in placed.values():  # the placed rectangles over the render: what a failure is read against
        p0 = (int(box["x"] + r[0]), int(box["y"] + r[1]))
        cv2.rectangle(overlay, p0, (int(box["x"] + r[2]), int(box["y"] + r[3])), (0, 0, 255), 1)
    cv2.imwrite(str(ARTIFACTS / f"viewer-labels-{name}.png"), overlay)

    changed = np.abs(on.astype(np.int16) - off.astype(np.int16)).max(axis=2) > 24
    covered = _covered(page, changed.shape)
    changed &= ~covered  # the "Show labels" checkbox itself changes too
    inside = np.zeros_like(changed)
    pad = 2
    for r in placed.values():
        x0, y0 = int(box["x"] + r[0]) - pad, int(box["y"] + r[1]) - pad
        x1, y1 = int(box["x"] + r[2]) + pad + 1, int(box["y"] + r[3]) + pad + 1
        if not covered[int(box["y"] + (r[1] + r[3]) / 2), int(box["x"] + (r[0] + r[2]) / 2)]:
            assert changed[max(y0, 0) : y1, max(x0, 0) : x1].sum() > 20, f"nothing drawn in the rectangle {r}"
        inside[max(y0, 0) : y1, max(x0, 0) : x1] = True
    stray = changed & ~inside
    if stray.any():
        debug = overlay.copy()
        debug[stray] = (255, 0, 255)
        cv2.imwrite(str(ARTIFACTS / f"viewer-labels-{name}-stray.png"), debug)
    assert stray.sum() == 0, f"{int(stray.sum())} label pixels outside the placed rectangles ({name})"
    for a, b in itertools.combinations(placed.values(), 2):
        apart = a[2] <= b[0] or b[2] <= a[0] or a[3] <= b[1] or b[3] <= a[1]
        assert apart, f"labels {a} and {b} overlap"
    return in_canvas_px


def test_labels_never_overlap_and_come_back_when_zoomed(building: Any, browser: Any) -> None:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    viewer, ids = building
    page = browser.new_page(viewport={"width": 1200, "height": 800})
    errors: list[str] = []
    page.on("pageerror", lambda exc: errors.append(str(exc)))
    try:
        page.goto(viewer.url)
        page.locator("canvas").first.wait_for(timeout=60000)
        cid, client = _client(viewer)
        # Headless Chromium renders WebGL in software, which viser announces: the notice is closed so the
        # pictures show the view alone (it is a page overlay, which the pixel test leaves out anyway).
        from playwright.sync_api import TimeoutError as NoNotice

        with contextlib.suppress(NoNotice):  # none: a real GPU, or a later viser
            page.locator(".mantine-Notification-closeButton").first.click(timeout=20000)
        overview = _check_drawn_labels(page, viewer, cid, "overview")
        assert 3 <= len(overview) < len(ids), f"{len(overview)} of {len(ids)} labels shown from above the building"
        print(f"{len(overview)} of {len(ids)} labels placed from above the building")
        left_out = [i for i in ids if str(i) not in overview]

        # A landmark selected on the dashboard (PUT /viewer/focus calls this) is outlined and labelled first.
        assert viewer.map_id is not None
        viewer.focus(viewer.map_id, left_out[0])
        _wait("the selection outlined", lambda: "/selection" in viewer._handles)
        _wait("the selected landmark's label placed", lambda: str(left_out[0]) in viewer.label_layouts.get(cid, {}))
        viewer.focus(viewer.map_id, None)
        _wait("the outline gone", lambda: "/selection" not in viewer._handles)

        # Zoom onto another landmark whose label was left out: it comes back.
        _, cx, cy = ids[left_out[1]]
        client.camera.position = (cx, cy - 2.5, 3.5)  # viser's position moves the look-at point with it:
        client.camera.look_at = (cx, cy, 0.5)  # so the look-at point second
        _wait("the zoomed view's layout", lambda: str(left_out[1]) in viewer.label_layouts.get(cid, {}))
        _check_drawn_labels(page, viewer, cid, "zoomed")
    finally:
        page.close()
    assert not errors, errors
