"""Triangle meshes built from boxes and cylinders, each part with its own colour.

A :class:`Mesh` is vertices (V, 3) float64 in the map frame, faces (F, 3) int, and one RGB colour in
[0, 1] per face. Objects are unions of parts; nothing here needs watertight or manifold output,
only triangles a ray caster can hit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

F64 = NDArray[np.float64]

_BOX_FACES = np.array(
    [
        [0, 2, 1], [0, 3, 2],  # bottom (z-)
        [4, 5, 6], [4, 6, 7],  # top (z+)
        [0, 1, 5], [0, 5, 4],  # y-
        [2, 3, 7], [2, 7, 6],  # y+
        [1, 2, 6], [1, 6, 5],  # x+
        [3, 0, 4], [3, 4, 7],  # x-
    ]
)  # fmt: skip


@dataclass
class Mesh:
    vertices: F64
    faces: NDArray[np.int64]
    colors: F64

    @staticmethod
    def empty() -> Mesh:
        return Mesh(np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3)))

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    def transformed(self, yaw: float, x: float, y: float, z: float = 0.0) -> Mesh:
        """The mesh rotated by ``yaw`` about +z, then translated by ``(x, y, z)``."""
        c, s = math.cos(yaw), math.sin(yaw)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return Mesh(self.vertices @ R.T + [x, y, z], self.faces.copy(), self.colors.copy())

    def triangles(self) -> NDArray[np.float32]:
        """(F, 3, 3) float32 corner coordinates, as a ray caster wants them."""
        return self.vertices[self.faces].astype(np.float32)


def concat(meshes: Sequence[Mesh]) -> Mesh:
    """One mesh holding all the parts."""
    meshes = [m for m in meshes if m.n_faces]
    if not meshes:
        return Mesh.empty()
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return Mesh(
        np.concatenate([m.vertices for m in meshes]),
        np.concatenate([m.faces + o for m, o in zip(meshes, offsets, strict=True)]),
        np.concatenate([m.colors for m in meshes]),
    )


def box(size: Sequence[float], centre: Sequence[float], color: Sequence[float], yaw: float = 0.0) -> Mesh:
    """An axis-aligned box (in its own frame) of ``size`` (lx, ly, lz) centred at ``centre``, turned by ``yaw``."""
    hx, hy, hz = (float(v) / 2 for v in size)
    v = np.array(
        [
            [-hx, -hy, -hz],
            [hx, -hy, -hz],
            [hx, hy, -hz],
            [-hx, hy, -hz],
            [-hx, -hy, hz],
            [hx, -hy, hz],
            [hx, hy, hz],
            [-hx, hy, hz],
        ]
    )
    m = Mesh(v, _BOX_FACES.copy(), np.tile(np.asarray(color, dtype=np.float64), (12, 1)))
    return m.transformed(yaw, float(centre[0]), float(centre[1]), float(centre[2]))


def cylinder(
    radius: float, height: float, base: Sequence[float], color: Sequence[float], sections: int = 16, axis: str = "z"
) -> Mesh:
    """A closed cylinder standing on ``base`` (x, y, z of its bottom centre) along ``axis`` (z, or x/y lying)."""
    a = np.linspace(0, 2 * math.pi, sections, endpoint=False)
    ring = np.stack([radius * np.cos(a), radius * np.sin(a)], axis=1)
    bottom = np.column_stack([ring, np.zeros(sections)])
    top = np.column_stack([ring, np.full(sections, height)])
    v = np.concatenate([bottom, top, [[0.0, 0.0, 0.0], [0.0, 0.0, height]]])
    cb, ct = 2 * sections, 2 * sections + 1
    faces = []
    for i in range(sections):
        j = (i + 1) % sections
        faces += [[i, j, sections + j], [i, sections + j, sections + i], [cb, j, i], [ct, sections + i, sections + j]]
    if axis == "x":
        v = v[:, [2, 0, 1]]
    elif axis == "y":
        v = v[:, [0, 2, 1]]
    f = np.asarray(faces, dtype=np.int64)
    return Mesh(v + np.asarray(base, dtype=np.float64), f, np.tile(np.asarray(color, dtype=np.float64), (len(f), 1)))
