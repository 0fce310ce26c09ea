"""Ray casting a world with Embree: shaded RGB, planar depth, per-pixel instance ids.

Chosen over MuJoCo/EGL: Embree (``embreex``) needs no GL libraries or display, runs on any core
(one scene per process, thread-safe queries) and was measured at about 9 ms for 320x240 rays here.
Ray directions are ``R @ (x_n, y_n, 1)``, so Embree's hit distance is already the **planar** depth
(z along the optical axis), not the ray length.
"""

from __future__ import annotations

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
        self._scene = rtcore_scene.EmbreeScene()
        self._mesh = mesh_construction.TriangleMesh(self._scene, mesh.triangles())
        light = np.asarray(world.light, dtype=np.float32)
        self.light = light / np.linalg.norm(light)
        self.ambient = np.float32(world.ambient)
        self._rays: dict[tuple[int, int, float, float], NDArray[np.float32]] = {}

    def _camera_rays(self, K: CameraIntrinsics) -> NDArray[np.float32]:
        key = (K.width, K.height, K.fx, K.cx)
        rays = self._rays.get(key)
        if rays is None:
            xn, yn = K.ray_maps()
            rays = np.stack([xn.ravel(), yn.ravel(), np.ones(xn.size, np.float32)], axis=1)
            self._rays[key] = rays
        return rays

    def render(self, K: CameraIntrinsics, T_map_camera: F64, shade: bool = True) -> RenderedView:
        d_cam = self._camera_rays(K)
        R = T_map_camera[:3, :3].astype(np.float32)
        dirs = np.ascontiguousarray(d_cam @ R.T)
        origins = np.ascontiguousarray(np.broadcast_to(T_map_camera[:3, 3].astype(np.float32), dirs.shape))
        hit: dict[str, NDArray[Any]] = self._scene.run(origins, dirs, output=1)
        prim = hit["primID"]
        ok = prim >= 0
        depth = np.where(ok, hit["tfar"], 0.0).astype(np.float32)
        ids = np.zeros(len(prim), np.int32)
        ids[ok] = self.face_ids[prim[ok]]
        if not shade:
            blank = np.zeros((K.height, K.width, 3), np.uint8)
            return RenderedView(blank, depth.reshape(K.height, K.width), ids.reshape(K.height, K.width))
        # Lambert shading: normals turned toward the camera, one light, ambient, texture noise.
        color = np.zeros((len(prim), 3), np.float32)
        n = hit["Ng"][ok]
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
        flip = np.einsum("ij,ij->i", n, dirs[ok]) > 0
        n[flip] *= -1
        diffuse = np.clip(n @ self.light, 0.0, 1.0) * 0.5 + np.abs(n[:, 2]) * 0.1 + 0.25
        p = origins[ok] + dirs[ok] * hit["tfar"][ok, None]
        cell = np.floor(p * 25.0).astype(np.int64)
        noise = ((cell[:, 0] * 73856093) ^ (cell[:, 1] * 19349663) ^ (cell[:, 2] * 83492791)) % 1000 / 1000.0
        intensity = ((self.ambient + diffuse) * (0.92 + 0.16 * noise)).astype(np.float32)
        color[ok] = self.face_colors[prim[ok]] * intensity[:, None]
        rgb = np.clip(color * 255.0, 0, 255).astype(np.uint8).reshape(K.height, K.width, 3)
        return RenderedView(rgb, depth.reshape(K.height, K.width), ids.reshape(K.height, K.width))
