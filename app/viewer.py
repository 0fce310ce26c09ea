"""The viser 3D view: one scene per selected map, refreshed a few times a second from the service's events.

viser (measured with 1.1.1) runs its own HTTP + websocket server in its own thread and event loop, so
it is not mounted into FastAPI: it binds to the configured host on its own port (viser moves to the
next free port when that one is taken, so the real port is read back and reported by
``/api/v1/viewer``), and the dashboard embeds it in an iframe. Its web client ships in the wheel.

What it draws comes from two places only, so it never reaches into the engines or creates one: the
database (committed state: the maps, their grids, a map's landmarks when it is selected) and the
service's event bus (:class:`app.events.EventBus`), which it listens to: ``landmark`` events (each
committed change) keep the selected map's landmarks current, ``query`` events give the goal and path,
``robot`` events say when a robot left, and the in-process ``view`` event of each mapped frame gives the
robot's pose, image and points and the map's tentative tracks. What it shows and highlights follows
:meth:`Viewer.focus` (the dashboard's ``PUT /api/v1/viewer/focus``) and clicks on its boxes. Labels are
laid out per browser (:mod:`app.viewer_layout`).

The scene is state, not a log of events: the listener only records the latest of each, and a daemon
thread at ``rate_hz`` draws it, sending only what changed. A 30 Hz robot stream therefore costs browsers
at most ``rate_hz`` updates per second, and the point cloud is capped at ``max_points``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np

from app.viewer_layout import Camera, Label, em_px, framing, layout, scene_height
from engine.classes import CLASS_COLORS, CLASSES
from engine.occupancy.mapio import MapMode, cells_to_image

if TYPE_CHECKING:
    from app.service import Service
    from engine.camera import CameraIntrinsics
    from engine.registration import Landmark

log = logging.getLogger("semmap.viewer")


def _yaw_wxyz(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))


def _matrix_wxyz(R: np.ndarray) -> tuple[float, float, float, float]:
    from engine.transforms import matrix_to_quaternion

    x, y, z, w = (float(v) for v in matrix_to_quaternion(R))
    return (w, x, y, z)


@dataclass(frozen=True)
class _Box:
    """A landmark or tentative track as drawn: its footprint (metres, radians, map frame), height range
    (metres, map z) and class. ``key`` is the engine's id within the map; ``label_id`` the REST API's."""

    key: int
    class_name: str
    cx: float
    cy: float
    length: float
    width: float
    yaw: float
    z_min: float
    z_max: float
    label_id: int | None = None

    @classmethod
    def of_event(cls, e: Mapping[str, Any]) -> _Box:
        """From a ``landmark`` event (:func:`app.events.event_json`)."""
        fp = e["footprint"]
        return cls(int(e["engine_id"]), e["class"], fp["cx"], fp["cy"], fp["length"], fp["width"], fp["yaw"],
                   e["z_min"], e["z_max"], e["id"])  # fmt: skip

    @classmethod
    def of_track(cls, lm: Landmark) -> _Box:
        """From a registrar snapshot (a tentative track)."""
        fp = lm.footprint
        return cls(abs(lm.id), lm.class_name, fp.cx, fp.cy, fp.length, fp.width, fp.yaw, lm.z_min, lm.z_max)


@dataclass(frozen=True)
class _RobotView:
    """A robot's last mapped frame: where its camera was (T_map_camera, 4x4 metres), a small RGB copy of
    its image, and the camera (for the frustum's field of view)."""

    map_id: int
    T_map_camera: np.ndarray
    thumbnail: np.ndarray | None
    intrinsics: CameraIntrinsics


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
        # What the bus told (guarded by _lock): the selected map's landmarks by engine id, each map's
        # latest tentative tracks, each robot's last view, the selected map's latest points.
        self._landmarks: dict[int, _Box] = {}
        self._tentative: dict[int, list[_Box]] = {}
        self._robots: dict[str, _RobotView] = {}
        self._points: deque[np.ndarray] = deque(maxlen=40)
        self._goal: dict[str, Any] | None = None
        self._goal_shown: Any = None
        self.selected: int | None = None  # the highlighted landmark (REST id)
        self._focus: tuple[int, int | None] | None = None  # a focus() not yet applied: (map id, landmark id)
        self._focus_map: int | None = None  # the map the last applied focus() switched to
        self._selection_shown: Any = None
        # Labels are laid out per browser (app.viewer_layout): what each one shows, by client id.
        self._labels: list[Label] = []
        self._client_labels: dict[int, dict[str, tuple[Label, Any]]] = {}
        self.label_layouts: dict[int, dict[str, tuple[float, float, float, float]]] = {}
        self.label_canvas: dict[int, tuple[int, int]] = {}  # the canvas (px) each layout is for
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._grid_key: Any = None
        self._floor: tuple[float, float, float, float] | None = None  # the grid's centre and size (metres)
        self._framed: dict[int, tuple[float, np.ndarray]] = {}  # per browser: the canvas aspect and the camera
        # position it was framed for
        self._dirty = threading.Event()
        self._dirty.set()
        self._labels_dirty = threading.Event()
        self._restyle = threading.Event()  # a filter changed: draw the landmarks afresh
        self._build_gui()
        self.server.on_client_connect(self._on_client)
        service.bus.listen(self._on_event)
        self._thread = threading.Thread(target=self._loop, name="viewer", daemon=True)
        self._thread.start()
        log.info("viser 3D view on http://%s:%d", host, self.port)

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    # ------------------------------------------------------------ GUI
    def _build_gui(self) -> None:
        gui = self.server.gui
        # A sidebar beside the canvas, not a panel over it (labels under it would be hidden); no share
        # button (it tunnels the view to viser's public relay).
        gui.configure_theme(control_width="small", show_share_button=False)
        gui.main_panel.dock_right()
        names = list(self._maps().values())
        self.gui_map = gui.add_dropdown("Map", options=tuple(names) or ("(no maps)",))
        self.gui_follow = gui.add_checkbox("Follow robot", initial_value=False)
        self.gui_points = gui.add_checkbox("Show points", initial_value=True)
        self.gui_tracks = gui.add_checkbox("Show tentative", initial_value=True)
        self.gui_labels = gui.add_checkbox("Show labels", initial_value=True)
        gui.add_markdown(
            "Boxes: confirmed landmarks (faint: tentative; outlined: the one selected here or on the dashboard). "
            "Yellow: each connected robot's camera, its last image and its path. Labels that would overlap are "
            "left out: zoom in to see them. Click a box to select it."
        )
        self.gui_classes = {}
        with gui.add_folder("Classes"):
            for name in CLASSES:
                self.gui_classes[name] = gui.add_checkbox(name, initial_value=True)

        # The callbacks run in viser's threads: they only flag what the drawing thread is to do (another map
        # is noticed by _refresh itself).
        @self.gui_map.on_update
        def _(_: Any) -> None:
            self._dirty.set()

        for cb in (*self.gui_classes.values(), self.gui_tracks, self.gui_points):

            @cb.on_update
            def _(_: Any) -> None:
                self._restyle.set()
                self._dirty.set()

        @self.gui_labels.on_update
        def _(_: Any) -> None:
            self._labels_dirty.set()

    def _on_client(self, client: Any) -> None:
        """A browser connected: lay its labels out again whenever its camera moves."""

        @client.camera.on_update
        def _(_: Any) -> None:
            self._labels_dirty.set()

        self._labels_dirty.set()

    def _maps(self) -> dict[int, str]:
        """The maps' names by id, from the database."""
        from sqlalchemy import select

        from app.db.models import MapRow

        with self.service.sessions() as db:
            return {int(i): str(n) for i, n in db.execute(select(MapRow.id, MapRow.name).order_by(MapRow.id))}

    def _stored_landmarks(self, map_id: int) -> dict[int, _Box]:
        """A map's confirmed landmarks as the database holds them."""
        from sqlalchemy import select

        from app.db.models import LandmarkRow as L

        query = select(L.engine_id, L.class_name, L.cx, L.cy, L.length, L.width, L.yaw, L.z_min, L.z_max, L.id)
        with self.service.sessions() as db:
            rows = db.execute(query.where(L.map_id == map_id, L.state == "confirmed")).all()
        boxes = [_Box(r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8], r[9]) for r in rows]
        return {b.key: b for b in boxes}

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
        self._selection_shown = None
        self._labels = []
        self._floor = None
        self._framed.clear()
        self._clear_client_labels()

    def _clear_client_labels(self) -> None:
        for shown in self._client_labels.values():
            for _, handle in shown.values():
                _remove_handle(handle)
        self._client_labels.clear()
        self.label_layouts.clear()

    def _remove(self, key: str) -> None:
        h = self._handles.pop(key, None)
        if h is not None:
            _remove_handle(h)

    # ------------------------------------------------------------ inputs
    def notify(self) -> None:
        """Something changed: redraw soon (the bus's events do this by themselves)."""
        self._dirty.set()

    def focus(self, map_id: int, landmark_id: int | None) -> None:
        """Show a map and highlight one of its landmarks (REST id; None: none), as the dashboard asks when
        its operator selects one. The 3D view is one scene for everyone watching it: the last choice,
        made here or by clicking a box, holds."""
        with self._lock:  # applied by the drawing thread (_apply_focus), which alone sets viser's GUI
            self._focus = (map_id, landmark_id)
            self.selected = landmark_id
        self._dirty.set()

    def _apply_focus(self, maps: dict[int, str]) -> None:
        with self._lock:
            focus, self._focus = self._focus, None
        if focus is None or focus[0] not in maps:
            return
        name = maps[focus[0]]
        with self._lock:
            self.selected = focus[1]  # again: a map switch under way when focus() was called reset it
        self._focus_map = focus[0]  # a switch to it keeps the highlight (_select)
        if self.gui_map.value != name:
            if name not in self.gui_map.options:
                self.gui_map.options = (*self.gui_map.options, name)
            self.gui_map.value = name

    def set_goal(self, map_id: int, goal: dict[str, Any] | None, path: list[list[float]] | None) -> None:
        """Show a query's goal (a Nav2 goal pose, map frame) and path ([x, y] metres); the bus's ``query``
        events call it too."""
        with self._lock:
            self._goal = {"map_id": map_id, "goal": goal, "path": path} if goal else None
        self._dirty.set()

    def _on_event(self, event: dict[str, Any]) -> None:
        """The bus's listener (in the publisher's thread: it records, the loop draws)."""
        kind = event.get("type")
        if kind == "landmark":
            with self._lock:
                if event["map_id"] != self.map_id:
                    return
                box = _Box.of_event(event)
                if event["state"] == "confirmed":
                    self._landmarks[box.key] = box
                else:
                    self._landmarks.pop(box.key, None)
        elif kind == "view":
            self._on_view(event)
        elif kind == "query" and event.get("goal"):
            self.set_goal(event["map_id"], event["goal"], event.get("path"))
        elif kind == "grid":
            pass  # redrawn from the database (_draw_grid sees the map's new updated_at)
        elif kind == "robot" and event.get("connected") is False:
            with self._lock:  # a robot that left is not drawn where it last was
                self._robots.pop(str(event.get("robot_id")), None)
        else:
            return
        self._dirty.set()

    def _on_view(self, event: Mapping[str, Any]) -> None:
        """A mapped frame's ``view`` event (:meth:`app.robot_stream.RobotStream._publish_view`)."""
        map_id = event["map_id"]
        view = _RobotView(map_id, event["T_map_camera"], thumbnail(event["color"]), event["intrinsics"])
        tentative = [_Box.of_track(t) for t in event["tentative"]]
        points = _sample(event["points"])
        with self._lock:
            self._robots[event["robot_id"]] = view
            self._tentative[map_id] = tentative
            if map_id == self.map_id and points is not None:
                self._points.append(points)

    # ------------------------------------------------------------ loop
    def _loop(self) -> None:
        period = 1.0 / self.rate_hz
        last: dict[int, str] = {}
        checked = 0.0
        while not self._stop.wait(period):
            try:
                maps = last
                if time.monotonic() - checked > 2.0:
                    maps, checked = self._maps(), time.monotonic()
                if maps != last:
                    names = list(maps.values())
                    if names:
                        self.gui_map.options = tuple(names)
                        if self.gui_map.value not in names:
                            # Follow the map a robot streams to, else the first one.
                            self.gui_map.value = self._active_map_name(maps) or names[0]
                    self._dirty.set()
                    last = maps
                if self._focus is not None:
                    self._apply_focus(self._maps())
                if self._dirty.is_set():
                    self._dirty.clear()
                    self._refresh()
                if self._labels_dirty.is_set():
                    self._labels_dirty.clear()
                    self._draw_labels()
            except Exception:
                log.exception("viewer refresh failed")

    def _active_map_name(self, maps: dict[int, str]) -> str | None:
        """The map of a robot's latest mapped frame (the first such robot's), if one has mapped any."""
        with self._lock:
            views = list(self._robots.values())
        return next((maps[v.map_id] for v in views if v.map_id in maps), None)

    def _select(self, map_id: int) -> None:
        """Show another map: its landmarks as stored, kept current by the bus from then on."""
        self._clear_scene()
        with self._lock:
            self.map_id = map_id
            self._landmarks = {}
            self._points.clear()
            if self._focus_map != map_id:  # switched in viser's own menu: the dashboard's highlight is another map's
                self.selected = None
            self._focus_map = None
        stored = self._stored_landmarks(map_id)
        with self._lock:
            if self.map_id == map_id:
                self._landmarks = stored

    def _refresh(self) -> None:
        row = self.service.map_by_name(str(self.gui_map.value))
        if row is None:
            return
        if row.id != self.map_id:
            self._select(row.id)
        if self._restyle.is_set():
            self._restyle.clear()
            self._shown.clear()
            self._clear_landmarks()
        self._draw_grid(row)
        with self._lock:
            lms = list(self._landmarks.values())
            tentative = list(self._tentative.get(row.id, ())) if self.gui_tracks.value else []
            robots = {rid: v for rid, v in self._robots.items() if v.map_id == row.id}
        self._draw_landmarks(lms, tentative)
        self._draw_selection(lms)
        self._draw_robots(robots)
        self._draw_points()
        self._draw_goal(row.id)
        self._set_labels(lms)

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
        # Look at the floor from above and to the south: a browser's first view (before its canvas is known)
        # for a square canvas, then each browser's framed for its own canvas (_frame).
        self._floor = (ox + w / 2, oy + h / 2, w, h)
        self._framed.clear()
        position, look_at = framing(*self._floor, math.radians(75), 1.0)
        self.server.initial_camera.up = (0.0, 0.0, 1.0)
        self.server.initial_camera.position = position
        self.server.initial_camera.look_at = look_at
        self._labels_dirty.set()

    def _frame(self, client: Any, camera: Camera) -> None:
        """Show a browser the whole floor, framed for its canvas: once per map shown, and again when its canvas
        changes shape (the control panel docks, the window is resized) while the camera is still where it was
        put."""
        if self._floor is None:
            return
        aspect = camera.width / camera.height
        done = self._framed.get(client.client_id)
        if done is not None:
            framed_aspect, put = done
            if abs(aspect / framed_aspect - 1) < 0.05 or float(np.linalg.norm(camera.t - put)) > 0.05:
                return
        position, look_at = framing(*self._floor, camera.fov_y, aspect)
        self._framed[client.client_id] = (aspect, np.asarray(position))
        client.camera.up_direction = (0.0, 0.0, 1.0)
        client.camera.position = position
        client.camera.look_at = look_at

    def _draw_landmarks(self, lms: Iterable[_Box], tentative: Iterable[_Box]) -> None:
        scene = self.server.scene
        wanted: dict[str, tuple[Any, ...]] = {}
        for lm, prefix, opacity in [(x, "/landmarks/", 0.55) for x in lms] + [
            (x, "/tentative/", 0.15) for x in tentative
        ]:
            if not self.gui_classes[lm.class_name].value:
                continue
            key = f"{prefix}{lm.key}"
            sig = (round(lm.cx, 2), round(lm.cy, 2), round(lm.length, 2), round(lm.width, 2), round(lm.yaw, 2),
                   round(lm.z_min, 2), round(lm.z_max, 2), lm.class_name)  # fmt: skip
            wanted[key] = sig
            if self._shown.get(hash(key)) == sig:
                continue
            self._remove(key)
            handle = self._handles[key] = scene.add_box(
                key, color=CLASS_COLORS[lm.class_name], opacity=opacity, **_box_pose(lm)
            )
            if prefix == "/landmarks/" and lm.label_id is not None:
                handle.on_click(self._clicked(lm.label_id))
            self._shown[hash(key)] = sig
        for key in [k for k in self._handles if k.startswith(("/landmarks/", "/tentative/"))]:
            if key not in wanted:
                self._remove(key)
                self._shown.pop(hash(key), None)

    def _clicked(self, landmark_id: int) -> Any:
        def on_click(_: Any) -> None:
            with self._lock:
                self.selected = landmark_id
            self._dirty.set()

        return on_click

    def _draw_selection(self, lms: Iterable[_Box]) -> None:
        """The selected landmark's outline: a dark wireframe a little larger than its box."""
        lm = next((x for x in lms if self.selected is not None and x.label_id == self.selected), None)
        sig = None if lm is None else (lm.cx, lm.cy, lm.length, lm.width, lm.yaw, lm.z_min, lm.z_max)
        if sig == self._selection_shown:
            return
        self._selection_shown = sig
        self._remove("/selection")
        if lm is None:
            return
        self._handles["/selection"] = self.server.scene.add_box(
            "/selection", color=(20, 20, 20), wireframe=True, **_box_pose(lm, grow=0.12)
        )

    # ------------------------------------------------------------ labels
    def _set_labels(self, lms: Iterable[_Box]) -> None:
        """What may be labelled, most important first: the selected landmark, then by id."""
        shown = [x for x in lms if self.gui_classes[x.class_name].value]
        shown.sort(key=lambda x: (x.label_id != self.selected, x.label_id if x.label_id is not None else x.key))
        labels = [Label(_label_key(x), _label_text(x), (x.cx, x.cy, x.z_max + 0.1)) for x in shown]
        if labels != self._labels:
            self._labels = labels
            self._labels_dirty.set()

    def _draw_labels(self) -> None:
        """Each browser's labels, laid out for its camera (:func:`app.viewer_layout.layout`) and sized so that
        each is drawn as large as the layout assumed: a scene-sized label whose world height gives the em at
        its depth, resized whenever the camera moves."""
        clients = self.server.get_clients()
        for per_browser in (self._client_labels, self.label_layouts, self.label_canvas, self._framed):
            for cid in [c for c in per_browser if c not in clients]:
                per_browser.pop(cid)
        labels = self._labels if self.gui_labels.value else []
        for cid, client in clients.items():
            try:
                self._draw_client_labels(cid, client, labels)
            except Exception:  # one browser leaving mid-way leaves the others' labels drawn
                if cid in self.server.get_clients():
                    log.warning("labels for browser %d not drawn", cid, exc_info=True)

    def _draw_client_labels(self, cid: int, client: Any, labels: list[Label]) -> None:
        cam = client.camera
        try:
            if not cam.image_height or not cam.image_width:
                return
            camera = Camera.from_wxyz(cam.wxyz, cam.position, cam.fov, cam.image_width, cam.image_height)
        except AssertionError:  # viser has not heard this browser's camera yet
            return
        self._frame(client, camera)
        em = em_px(camera)
        placed = layout(labels, camera, em)
        shown = self._client_labels.setdefault(cid, {})
        by_key = {lb.key: lb for lb in labels}
        for key in [k for k in shown if k not in placed or shown[k][0] != by_key[k]]:
            _remove_handle(shown.pop(key)[1])
        for key, at in placed.items():
            height = scene_height(camera, at.depth, em)
            if key in shown:
                handle = shown[key][1]
                if abs(handle.font_scene_height - height) > 0.02 * height:
                    handle.font_scene_height = height
                continue
            lb = by_key[key]
            handle = client.scene.add_label(
                f"/labels/{key}", lb.text, position=lb.anchor, anchor="bottom-center",
                font_size_mode="scene", font_scene_height=height,
            )  # fmt: skip
            shown[key] = (lb, handle)
        self.label_layouts[cid] = {k: at.rect for k, at in placed.items()}
        self.label_canvas[cid] = (camera.width, camera.height)

    def _draw_robots(self, robots: Mapping[str, _RobotView]) -> None:
        scene = self.server.scene
        for key in [k for k in self._handles if k.startswith("/robots/")]:
            rid = key[len("/robots/") :].removesuffix("-trail")
            if rid not in robots:
                self._remove(key)
                self._trails.pop(rid, None)
        for rid, view in robots.items():
            T, thumb, K = view.T_map_camera, view.thumbnail, view.intrinsics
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
        self.service.bus.unlisten(self._on_event)
        self._stop.set()
        self._thread.join(5)
        try:
            self.server.stop()
        except Exception:
            log.debug("viser stop failed")


def _box_pose(b: _Box, grow: float = 0.0) -> dict[str, Any]:
    """viser's ``add_box`` size and pose of a landmark's box (at least 5 cm each way), ``grow`` metres larger."""
    h = max(b.z_max - b.z_min, 0.05)
    return {
        "dimensions": (max(b.length, 0.05) + grow, max(b.width, 0.05) + grow, h + grow),
        "wxyz": _yaw_wxyz(b.yaw),
        "position": (b.cx, b.cy, b.z_min + h / 2),
    }


def _label_key(b: _Box) -> str:
    """A label's key: the landmark's REST id (what ``label_layouts`` and the dashboard speak of)."""
    return str(b.label_id) if b.label_id is not None else f"engine-{b.key}"


def _label_text(b: _Box) -> str:
    return f"{b.class_name} #{b.key if b.label_id is None else b.label_id}"


def _remove_handle(handle: Any) -> None:
    try:
        handle.remove()
    except Exception:
        log.debug("could not remove %r", handle)


def _sample(points: list[np.ndarray]) -> np.ndarray | None:
    """Every 4th point of a frame's observations (N, 3) float32, map frame; None without any."""
    chunks = [p[::4] for p in points if len(p)]
    return np.concatenate(chunks).astype(np.float32, copy=False) if chunks else None


def thumbnail(bgr: np.ndarray | None, width: int = 160) -> np.ndarray | None:
    """A small RGB copy of a BGR frame for the camera frustum."""
    if bgr is None:
        return None
    h = max(1, round(bgr.shape[0] * width / bgr.shape[1]))
    small = cv2.resize(bgr, (width, h), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(small[:, :, ::-1])
