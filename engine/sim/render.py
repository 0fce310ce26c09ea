"""Ray casting a world with Embree: shaded RGB, planar depth, per-pixel instance ids.

Chosen over MuJoCo/EGL: Embree (``embreex``) needs no GL libraries or display, runs on any core
(one scene per process, thread-safe queries) and was measured at about 9 ms for 320x240 rays here.
Ray directions are ``R @ (x_n, y_n, 1)``, so Embree's hit distance is already the **planar** depth
(z along the optical axis), not the ray length.

Shading is per face: a face's colour under the light is fixed, and which of its sides the camera
sees depends only on the camera position, so each frame shades the faces (thousands) and looks the
colour up per pixel (hundreds of thousands) instead of normalising one normal per pixel. Embree
releases the GIL, so the rays are cast in two halves on two threads.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
from embreex import mesh_construction, rtcore_scene
from numpy.typing import NDArray

from engine.camera import CameraIntrinsics
from engine.sim.mesh import concat
from engine.sim.world import World
from engine.transforms import F64


@dataclass(frozen=True, eq=False)
class RenderedView:
    """``color`` uint8 (H, W, 3) RGB; ``depth_m`` float32 planar metres (0 = no hit);
    ``instance_ids`` int32 (H, W): object id, 0 for walls, floor and ceiling."""

    color: NDArray[np.uint8]
    depth_m: NDArray[np.float32]
    instance_ids: NDArray[np.int32]


class Renderer:
    """Holds one Embree scene of a world; :meth:`render` is a pure function of the camera pose."""

    def __init__(self, world: World) -> None:
        parts = [world.structure] + [o.mesh for o in world.objects]
        mesh = concat(parts)
        self.face_ids = np.concatenate(
            [np.zeros(world.structure.n_faces, np.int32)]
            + [np.full(o.mesh.n_faces, o.id, np.int32) for o in world.objects]
        )
        self.face_colors = mesh.colors.astype(np.float32)
        tri = mesh.triangles()
        self._scene = rtcore_scene.EmbreeScene()
        self._mesh = mesh_construction.TriangleMesh(self._scene, tri)
        light = np.asarray(world.light, dtype=np.float32)
        self.light = light / np.linalg.norm(light)
        self.ambient = np.float32(world.ambient)
        self._rays: dict[tuple[int, int, float, float], NDArray[np.float32]] = {}
        # Per face: its unit normal n, the plane offset n . v0, and its light intensity from either side (Lambert,
        # one light, ambient; the normal is turned toward the camera).
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), np.float32(1e-9))
        self._normals = n.astype(np.float32)
        self._offsets = np.einsum("ij,ij->i", self._normals, tri[:, 0]).astype(np.float32)
        lit = self._normals @ self.light
        tilt = np.abs(self._normals[:, 2]) * np.float32(0.1) + np.float32(0.25)
        front = self.ambient + (np.clip(lit, 0.0, 1.0) * np.float32(0.5) + tilt)  # seen from the side n points to
        back = self.ambient + (np.clip(-lit, 0.0, 1.0) * np.float32(0.5) + tilt)
        self._lit = np.stack([front, back]).astype(np.float32)
        self._threads = min(2, os.cpu_count() or 1)
        self._pool: ThreadPoolExecutor | None = None
        self._pool_pid = -1
        self._scene.run(np.zeros((1, 3), np.float32), np.array([[0.0, 0.0, 1.0]], np.float32), output=1)  # build it now

    def _camera_rays(self, K: CameraIntrinsics) -> NDArray[np.float32]:
        key = (K.width, K.height, K.fx, K.cx)
        rays = self._rays.get(key)
        if rays is None:
            xn, yn = K.ray_maps()
            rays = np.stack([xn.ravel(), yn.ravel(), np.ones(xn.size, np.float32)], axis=1)
            self._rays[key] = rays
        return rays

    def _cast(self, origins: NDArray[np.float32], dirs: NDArray[np.float32]) -> tuple[NDArray[Any], NDArray[Any]]:
        """(primID, tfar) per ray: two halves on two threads where there are two cores."""
        if self._threads < 2 or len(dirs) < 2:
            hit = self._scene.run(origins, dirs, output=1)
            return hit["primID"], hit["tfar"]
        if self._pool is None or self._pool_pid != os.getpid():  # a forked child gets a pool of its own
            self._pool = ThreadPoolExecutor(self._threads, thread_name_prefix="embree")
            self._pool_pid = os.getpid()
        h = len(dirs) // 2
        parts = [
            self._pool.submit(self._scene.run, origins[a:b], dirs[a:b], None, "INTERSECT", 1)
            for a, b in ((0, h), (h, len(dirs)))
        ]
        hits = [p.result() for p in parts]
        return np.concatenate([x["primID"] for x in hits]), np.concatenate([x["tfar"] for x in hits])

    def render(self, K: CameraIntrinsics, T_map_camera: F64, shade: bool = True) -> RenderedView:
        d_cam = self._camera_rays(K)
        R = T_map_camera[:3, :3].astype(np.float32)
        dirs = np.ascontiguousarray(d_cam @ R.T)
        eye = T_map_camera[:3, 3].astype(np.float32)
        origins = np.ascontiguousarray(np.broadcast_to(eye, dirs.shape))
        prim, tfar = self._cast(origins, dirs)
        ok = prim >= 0
        depth = np.where(ok, tfar, 0.0).astype(np.float32)
        ids = np.zeros(len(prim), np.int32)
        hit_prim = prim[ok]
        ids[ok] = self.face_ids[hit_prim]
        if not shade:
            blank = np.zeros((K.height, K.width, 3), np.uint8)
            return RenderedView(blank, depth.reshape(K.height, K.width), ids.reshape(K.height, K.width))
        # The camera sees a face's back where it stands behind the face's plane; texture noise per 4 cm cell.
        # Computed for every ray (misses at distance 0) and blanked after: cheaper than gathering the hits.
        back = (self._offsets - self._normals @ eye) > 0
        lit = np.where(back, self._lit[1], self._lit[0])
        p = dirs * np.where(ok, tfar, np.float32(0.0))[:, None]
        p += eye
        p *= np.float32(25.0)
        cell = np.floor(p, out=p).astype(np.int64)
        noise = ((cell[:, 0] * 73856093) ^ (cell[:, 1] * 19349663) ^ (cell[:, 2] * 83492791)) % 1000 / 1000.0
        face = np.maximum(prim, 0)
        color = self.face_colors[face]
        color *= (lit[face] * (0.92 + 0.16 * noise)).astype(np.float32)[:, None]
        color[~ok] = 0.0
        rgb = np.clip(color * 255.0, 0, 255).astype(np.uint8).reshape(K.height, K.width, 3)
        return RenderedView(rgb, depth.reshape(K.height, K.width), ids.reshape(K.height, K.width))
