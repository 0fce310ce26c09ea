"""Mapping methods scored by the harness: semmap's registrar and three baselines.

Each method is fed the same per-frame observations and returns landmarks as
:class:`MappedObject` (class, footprint, height range).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from engine.errors import InputError
from engine.footprint import Footprint
from engine.observation import Observation, WeakDetection
from engine.registration import Landmark, LandmarkState, Registrar, RegistrarConfig, View
from engine.registration.doorways import Doorways


@dataclass(frozen=True)
class MappedObject:
    class_name: str
    footprint: Footprint
    z_min: float
    z_max: float


class Method(Protocol):
    name: str

    def step(self, stamp_ns: int, observations: Sequence[Observation], view: View | None) -> None: ...

    def landmarks(self) -> list[MappedObject]: ...


class SemmapMethod:
    """The continuous-frame dynamic constraint (:class:`engine.registration.Registrar`)."""

    name = "semmap"

    def __init__(self, config: RegistrarConfig | None = None, doorways: Doorways | None = None) -> None:
        self.registrar = Registrar(config, doorways)

    def step(
        self,
        stamp_ns: int,
        observations: Sequence[Observation],
        view: View | None,
        weak: Sequence[Observation | WeakDetection] = (),
        source: str = "",
    ) -> None:
        self.registrar.step(stamp_ns, observations, view, weak, source)

    def landmarks(self) -> list[MappedObject]:
        return self._mapped(self.registrar.landmarks())

    def retired(self) -> list[MappedObject]:
        """Landmarks that negative evidence took off the map (for ``--errors``)."""
        lms = self.registrar.landmarks(include_retired=True)
        return self._mapped([lm for lm in lms if lm.state is LandmarkState.RETIRED])

    @staticmethod
    def _mapped(lms: Sequence[Landmark]) -> list[MappedObject]:
        return [MappedObject(lm.class_name, lm.footprint, lm.z_min, lm.z_max) for lm in lms]


class NaiveMethod:
    """Every detection becomes a landmark."""

    name = "naive"

    def __init__(self) -> None:
        self._out: list[MappedObject] = []

    def step(self, stamp_ns: int, observations: Sequence[Observation], view: View | None) -> None:
        self._out += [MappedObject(o.class_name, o.footprint, o.z_min, o.z_max) for o in observations]

    def landmarks(self) -> list[MappedObject]:
        return list(self._out)


@dataclass
class _Cluster:
    class_name: str
    points: NDArray[np.float64]
    centroid: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))


class DistanceMethod:
    """Greedy same-class merge: an observation joins the nearest landmark within 1 m, no temporal rule."""

    name = "distance"

    def __init__(self, radius_m: float = 1.0, max_points: int = 2000) -> None:
        self.radius, self.max_points = radius_m, max_points
        self._clusters: list[_Cluster] = []

    def step(self, stamp_ns: int, observations: Sequence[Observation], view: View | None) -> None:
        for o in observations:
            best, best_d = None, self.radius
            for c in self._clusters:
                if c.class_name != o.class_name:
                    continue
                d = float(np.linalg.norm(c.centroid[:2] - o.centroid[:2]))
                if d <= best_d:
                    best, best_d = c, d
            pts = o.points_map.astype(np.float64)
            if best is None:
                self._clusters.append(_Cluster(o.class_name, pts, pts.mean(axis=0)))
            else:
                merged = np.concatenate([best.points, pts])
                if len(merged) > self.max_points:
                    merged = merged[np.linspace(0, len(merged) - 1, self.max_points).astype(np.intp)]
                best.points, best.centroid = merged, merged.mean(axis=0)

    def landmarks(self) -> list[MappedObject]:
        return [
            MappedObject(
                c.class_name,
                Footprint.from_points_xy(c.points[:, :2]),
                float(c.points[:, 2].min()),
                float(c.points[:, 2].max()),
            )
            for c in self._clusters
        ]


class PaperMethod:
    """The source paper's pipeline as its public code behaves.

    Per class, a detection stream that stays continuous for ``stable_s`` (3 s) has its current
    cloud accepted, every accepted point a marker (timer restarts); at the end markers of a class
    are single-linkage clustered at ``link_m`` (2 m) and each cluster becomes a box: centre at the
    point mean, axes from PCA, extents from the points' spread along them.
    """

    name = "paper"

    def __init__(
        self, stable_s: float = 3.0, gap_s: float = 0.5, link_m: float = 2.0, points_per_cloud: int = 60
    ) -> None:
        self.stable_ns, self.gap_ns = int(stable_s * 1e9), int(gap_s * 1e9)
        self.link_m, self.per_cloud = link_m, points_per_cloud
        self._since: dict[str, int] = {}
        self._last: dict[str, int] = {}
        self._markers: dict[str, list[NDArray[np.float64]]] = {}

    def step(self, stamp_ns: int, observations: Sequence[Observation], view: View | None) -> None:
        by_class: dict[str, list[Observation]] = {}
        for o in observations:
            by_class.setdefault(o.class_name, []).append(o)
        for name, obs in by_class.items():
            if stamp_ns - self._last.get(name, -(10**18)) > self.gap_ns:
                self._since[name] = stamp_ns
            self._last[name] = stamp_ns
            if stamp_ns - self._since[name] >= self.stable_ns:
                for o in obs:
                    p = o.points_map.astype(np.float64)
                    take = np.linspace(0, len(p) - 1, min(len(p), self.per_cloud)).astype(np.intp)
                    self._markers.setdefault(name, []).append(p[take])
                self._since[name] = stamp_ns

    def landmarks(self) -> list[MappedObject]:
        out: list[MappedObject] = []
        for name, clouds in self._markers.items():
            pts = np.concatenate(clouds)
            pairs = cKDTree(pts[:, :2]).query_pairs(self.link_m, output_type="ndarray")
            n = len(pts)
            graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
            k, labels = connected_components(graph, directed=False)
            for c in range(k):
                out.append(_pca_box(name, pts[labels == c]))
        return out


def _pca_box(name: str, pts: NDArray[np.float64]) -> MappedObject:
    xy = pts[:, :2]
    mean = xy.mean(axis=0)
    if len(pts) < 3:
        return MappedObject(
            name,
            Footprint(float(mean[0]), float(mean[1]), 0.1, 0.1, 0.0),
            float(pts[:, 2].min()),
            float(pts[:, 2].max()),
        )
    cov = np.cov((xy - mean).T)
    w, v = np.linalg.eigh(cov)
    axis = v[:, int(np.argmax(w))]
    yaw = math.atan2(axis[1], axis[0])
    proj = (xy - mean) @ v
    ext = proj.max(axis=0) - proj.min(axis=0)
    fp = Footprint.from_cv(
        float(mean[0]), float(mean[1]), float(max(ext[1], 0.05)), float(max(ext[0], 0.05)), math.degrees(yaw)
    )
    return MappedObject(name, fp, float(pts[:, 2].min()), float(pts[:, 2].max()))


METHODS = {"semmap": SemmapMethod, "naive": NaiveMethod, "distance": DistanceMethod, "paper": PaperMethod}


def make_method(name: str) -> Method:
    try:
        return METHODS[name]()  # type: ignore[no-any-return]
    except KeyError:
        raise InputError(f"unknown method {name!r}; expected one of: {', '.join(METHODS)}") from None
