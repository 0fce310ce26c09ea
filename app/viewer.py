"""The viser 3D view: one scene per selected map, refreshed a few times a second from the engine.

viser (measured with 1.1.1) runs its own HTTP + websocket server in its own thread and event loop, so
it is not mounted into FastAPI: it binds to the configured host on its own port (viser moves to the
next free port when that one is taken, so the real port is read back and reported by
``/api/v1/viewer``), and the dashboard embeds it in an iframe. Its web client ships in the wheel.

The scene is state, not a log of events: a daemon thread at ``rate_hz`` reads the selected map's
landmarks (and tentative tracks) from its registrar and each robot's last view, and sends only what
changed. A 30 Hz robot stream therefore costs browsers at most ``rate_hz`` updates per second, and
the point cloud is capped at ``max_points``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from engine.classes import CLASS_COLORS, CLASSES
from engine.occupancy.mapio import MapMode, cells_to_image

if TYPE_CHECKING:
    from app.service import Service

log = logging.getLogger("semmap.viewer")


def _yaw_wxyz(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def _matrix_wxyz(R: np.ndarray) -> tuple[float, float, float, float]:
    from engine.transforms import matrix_to_quaternion

    x, y, z, w = (float(v) for v in matrix_to_quaternion(R))
    return (w, x, y, z)


class Viewer:
    def __init__(self, service: Service, host: str, port: int, rate_hz: float = 4.0, max_points: int = 20000) -> None:
        import viser

        self.service = service
        self.server = viser.ViserServer(host=host, port=port, label="semmap 3D", verbose=False)
        self.host = host
        self.port = int(self.server.get_port())
        self.rate_hz = rate_hz
        self.max_points = max_points
        self.map_id: int | None = None
        self._shown: dict[int, tuple[Any, ...]] = {}
        self._handles: dict[str, Any] = {}
        self._trails: dict[str, deque[tuple[float, float, float]]] = {}
        self._points: deque[np.ndarray] = deque(maxlen=40)
        self._goal: dict[str, Any] | None = None
        self._goal_shown: Any = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._grid_key: Any = None
        self._dirty = threading.Event()
        self._dirty.set()
        self._build_gui()
        self._thread = threading.Thread(target=self._loop, name="viewer", daemon=True)
        self._thread.start()
        log.info("viser 3D view on http://%s:%d", host, self.port)

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    # ------------------------------------------------------------ GUI
    def _build_gui(self) -> None:
        gui = self.server.gui
        names = self._map_names()
        self.gui_map = gui.add_dropdown("Map", options=tuple(names) or ("(no maps)",))
        self.gui_follow = gui.add_checkbox("Follow robot", initial_value=False)
        self.gui_points = gui.add_checkbox("Show points", initial_value=True)
        self.gui_tracks = gui.add_checkbox("Show tentative", initial_value=True)
        self.gui_classes = {}
        with gui.add_folder("Classes"):
            for name in CLASSES:
                self.gui_classes[name] = gui.add_checkbox(name, initial_value=True)

        @self.gui_map.on_update
        def _(_: Any) -> None:
            self._clear_scene()
            self._dirty.set()

        for cb in (*self.gui_classes.values(), self.gui_tracks, self.gui_points):

            @cb.on_update
            def _(_: Any) -> None:
                self._shown.clear()
                self._clear_landmarks()
                self._dirty.set()

    def _map_names(self) -> list[str]:
        from sqlalchemy import select

        from app.db.models import MapRow

        with self.service.sessions() as db:
            return list(db.scalars(select(MapRow.name).order_by(MapRow.id)))

    def _clear_landmarks(self) -> None:
        for key in [k for k in self._handles if k.startswith("/landmarks/") or k.startswith("/tentative/")]:
            self._remove(key)

    def _clear_scene(self) -> None:
        for key in list(self._handles):
            self._remove(key)
        self._shown.clear()
        self._trails.clear()
        self._points.clear()
        self._grid_key = None
        self._goal_shown = None

    def _remove(self, key: str) -> None:
        h = self._handles.pop(key, None)
        if h is not None:
            try:
                h.remove()
            except Exception:
                log.debug("could not remove %s", key)

    # ------------------------------------------------------------ inputs
    def notify(self) -> None:
        """The engine changed something (a frame was mapped, an operator corrected): refresh soon."""
        self._dirty.set()
    def set_goal(self, map_id: int, goal: dict[str, Any] | None, path: list[list[float]] | None) -> None:
        with self._lock:
            self._goal = {"map_id": map_id, "goal": goal, "path": path} if goal else None
        self._dirty.set()

    def add_points(self, map_id: int, points: np.ndarray) -> None:
        if self.map_id == map_id and len(points):
            with self._lock:
                self._points.append(points.astype(np.float32, copy=False))
        self._dirty.set()

    # ------------------------------------------------------------ loop
    def _loop(self) -> None:
        period = 1.0 / self.rate_hz
        last_names: list[str] = []
        checked = 0.0
        while not self._stop.wait(period):
            try:
                names = last_names
                if time.monotonic() - checked > 2.0:
                    names, checked = self._map_names(), time.monotonic()
                if names != last_names:
                    if names:
                        self.gui_map.options = tuple(names)
                        if self.gui_map.value not in names:
                            # Follow the map a robot streams to, else the first one.
                            self.gui_map.value = self._active_map_name(names) or names[0]
                    self._dirty.set()
                    last_names = names
                if self._dirty.is_set():
                    self._dirty.clear()
                    self._refresh()
            except Exception:
                log.exception("viewer refresh failed")

    def _active_map_name(self, names: list[str]) -> str | None:
        for s in self.service.streams.values():
            if s.hello.map_name in names:
                return s.hello.map_name
        return None

    def _refresh(self) -> None:
        row = self.service.map_by_name(str(self.gui_map.value))
        if row is None:
            return
        if row.id != self.map_id:
            self._clear_scene()
            self.map_id = row.id
        self._draw_grid(row)
        worker = self.service.map_worker(row.id)
        with worker.lock:
            lms = worker.registrar.landmarks()
            tentative = worker.registrar.tentative() if self.gui_tracks.value else []
        db_ids = dict(worker.db_ids)
        self._draw_landmarks(lms, tentative, db_ids)
        self._draw_robots(row.id)
        self._draw_points()
        self._draw_goal(row.id)

    def _draw_grid(self, row: Any) -> None:
        key = (row.id, row.updated_at, row.width, row.height)
        if key == self._grid_key or row.cells is None or not row.resolution:
            return
        from app.db.store import map_from_row

        grid = map_from_row(row)
        if grid is None:
            return
        img = cells_to_image(grid.data, MapMode.TRINARY, grid.occupied_thresh, grid.free_thresh)
        rgb = np.repeat(img[:, :, None], 3, axis=2)
        w, h = grid.width * grid.resolution, grid.height * grid.resolution
        ox, oy, _ = grid.origin
        self._remove("/map/grid")
        self._handles["/map/grid"] = self.server.scene.add_image(
            "/map/grid", rgb, w, h, format="png", position=(ox + w / 2, oy + h / 2, -0.01), cast_shadow=False
        )
        self._grid_key = key
        # Look at the floor from above and to the south, the whole map in view.
        cx, cy, span = ox + w / 2, oy + h / 2, max(w, h)
        self.server.initial_camera.up = (0.0, 0.0, 1.0)
        self.server.initial_camera.position = (cx, cy - 0.4 * span, 0.45 * span)
        self.server.initial_camera.look_at = (cx, cy, 0.0)
        for client in self.server.get_clients().values():
            client.camera.up_direction = (0.0, 0.0, 1.0)
            client.camera.position = (cx, cy - 0.4 * span, 0.45 * span)
            client.camera.look_at = (cx, cy, 0.0)

    def _draw_landmarks(self, lms: list[Any], tentative: list[Any], db_ids: dict[int, int]) -> None:
        scene = self.server.scene
        wanted: dict[str, tuple[Any, ...]] = {}
        for lm, prefix, opacity in [(x, "/landmarks/", 0.55) for x in lms] + [
            (x, "/tentative/", 0.15) for x in tentative
        ]:
            if not self.gui_classes[lm.class_name].value:
                continue
            fp = lm.footprint
            key = f"{prefix}{abs(lm.id)}"
            sig = (round(fp.cx, 2), round(fp.cy, 2), round(fp.length, 2), round(fp.width, 2), round(fp.yaw, 2),
                   round(lm.z_min, 2), round(lm.z_max, 2), lm.class_name)  # fmt: skip
            wanted[key] = sig
            if self._shown.get(hash(key)) == sig:
                continue
            h = max(lm.z_max - lm.z_min, 0.05)
            self._remove(key)
            self._remove(key + "/label")
            self._handles[key] = scene.add_box(
                key,
                color=CLASS_COLORS[lm.class_name],
                dimensions=(max(fp.length, 0.05), max(fp.width, 0.05), h),
                opacity=opacity,
                wxyz=_yaw_wxyz(fp.yaw),
                position=(fp.cx, fp.cy, lm.z_min + h / 2),
            )
            if prefix == "/landmarks/":
                label = f"{lm.class_name} #{db_ids.get(lm.id, lm.id)}"
                self._handles[key + "/label"] = scene.add_label(
                    key + "/label", label, position=(0.0, 0.0, h / 2 + 0.15)
                )
            self._shown[hash(key)] = sig
        for key in [k for k in self._handles if (k.startswith("/landmarks/") or k.startswith("/tentative/"))]:
            base = key[: -len("/label")] if key.endswith("/label") else key
            if base not in wanted:
                self._remove(key)
                self._shown.pop(hash(base), None)

    def _draw_robots(self, map_id: int) -> None:
        scene = self.server.scene
        for rid, stream in list(self.service.streams.items()):
            if stream.map_id != map_id or stream.last_view is None:
                continue
            T, thumb = stream.last_view
            K = stream.hello.intrinsics
            fov = 2 * math.atan(K.height / (2 * K.fy))
            key = f"/robots/{rid}"
            self._remove(key)
            self._handles[key] = scene.add_camera_frustum(
                key, fov=fov, aspect=K.width / K.height, scale=0.4, image=thumb, format="jpeg",
                wxyz=_matrix_wxyz(T[:3, :3]), position=tuple(float(v) for v in T[:3, 3]), color=(255, 193, 7),
            )  # fmt: skip
            trail = self._trails.setdefault(rid, deque(maxlen=600))
            p = (float(T[0, 3]), float(T[1, 3]), 0.02)
            if not trail or math.dist(trail[-1], p) > 0.05:
                trail.append(p)
            if len(trail) >= 2:
                pts = np.asarray(trail, dtype=np.float32)
                segs = np.stack([pts[:-1], pts[1:]], axis=1)
                self._remove(key + "-trail")
                self._handles[key + "-trail"] = scene.add_line_segments(
                    key + "-trail", segs, (255, 193, 7), thickness=0.03
                )
            if self.gui_follow.value:
                for client in self.server.get_clients().values():
                    client.camera.look_at = (float(T[0, 3]), float(T[1, 3]), 0.0)

    def _draw_points(self) -> None:
        with self._lock:
            chunks = list(self._points)
        self._remove("/points")
        if not chunks or not self.gui_points.value:
            return
        pts = np.concatenate(chunks)[-self.max_points :]
        colors = np.clip((pts[:, 2:3] / 2.0) * np.array([[60, 200, 255]]), 0, 255).astype(np.uint8)
        self._handles["/points"] = self.server.scene.add_point_cloud("/points", pts, colors, point_size=0.03)

    def _draw_goal(self, map_id: int) -> None:
        with self._lock:
            goal = self._goal
        if goal is self._goal_shown:
            return
        self._goal_shown = goal
        self._remove("/goal")
        self._remove("/goal-path")
        if not goal or goal["map_id"] != map_id:
            return
        pos = goal["goal"]["pose"]["position"]
        q = goal["goal"]["pose"]["orientation"]
        self._handles["/goal"] = self.server.scene.add_frame(
            "/goal",
            axes_length=0.5,
            axes_radius=0.03,
            position=(pos["x"], pos["y"], 0.05),
            wxyz=(q["w"], q["x"], q["y"], q["z"]),
        )
        path = goal.get("path") or []
        if len(path) >= 2:
            pts = np.asarray([[x, y, 0.04] for x, y in path], dtype=np.float32)
            segs = np.stack([pts[:-1], pts[1:]], axis=1)
            self._handles["/goal-path"] = self.server.scene.add_line_segments(
                "/goal-path", segs, (0, 200, 83), thickness=0.05
            )

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        try:
            self.server.stop()
        except Exception:
            log.debug("viser stop failed")


def thumbnail(bgr: np.ndarray | None, width: int = 160) -> np.ndarray | None:
    """A small RGB copy of a BGR frame for the camera frustum."""
    if bgr is None:
        return None
    h = max(1, round(bgr.shape[0] * width / bgr.shape[1]))
    small = cv2.resize(bgr, (width, h), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(small[:, :, ::-1])

