"""A simulated robot that streams a generated building's patrol to a semmap server.

Detections come from the simulator's **oracle** detector (ground-truth masks through the detector
noise model), sent as edge detections in each frame; the server registers them exactly as it would
a model's. Used by ``semmap robot sim``, ``semmap demo``, ``semmap bench ingest`` and the tests.
"""

from __future__ import annotations

import tempfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from app.client import ClientError, get_map, rest
from app.protocol import FrameMsg, Hello, TFEdge, detections_fields, encode_color_blob, encode_depth_blob
from engine.camera import CameraIntrinsics
from engine.depth import encode_depth
from engine.sim.noise import noise_preset, oracle_detect
from engine.sim.robot import RobotConfig
from engine.sim.run import SimFrame, make_run
from engine.sim.sequence import load_meta, replay
from engine.sim.world import World, generate_world
from engine.transforms import F64

CAMERA_FRAME = "camera_optical"


@dataclass
class SimSource:
    """A building, its camera, and the frames of one patrol (rendered now, or read from a recording)."""

    world: World
    seed: int
    noise: str
    intrinsics: CameraIntrinsics
    T_base_camera: F64
    frames: Iterable[SimFrame]
    n_frames: int

    @property
    def map_name(self) -> str:
        return f"sim-building-{self.world.seed}"

    def hello(self, map_name: str | None = None) -> dict[str, Any]:
        """The robot's ``hello`` (:class:`app.protocol.Hello`) as a map: the tests change its fields."""
        return Hello(
            map_name or self.map_name,
            self.intrinsics,
            camera_frame=CAMERA_FRAME,
            base_frame="base_link",
            fixed_frame="map",
            T_base_camera=self.T_base_camera,
            depth_encoding="16UC1",
            client="semmap-sim-robot (oracle detector)",
        ).to_json()


def live_source(
    seed: int, noise: str = "default", resolution: tuple[int, int] = (640, 480), max_frames: int | None = None
) -> SimSource:
    world = generate_world(seed)
    robot = RobotConfig(width=resolution[0], height=resolution[1])
    run = make_run(world, robot, noise_preset(noise), seed)
    n = run.n_frames if max_frames is None else min(run.n_frames, max_frames)
    return SimSource(world, seed, noise, run.intrinsics, run.T_base_camera, run.frames(shade=True, max_frames=n), n)


def recorded_source(path: str | Path, max_frames: int | None = None) -> SimSource:
    meta = load_meta(path)
    world = generate_world(int(meta["world_seed"]))
    K = CameraIntrinsics.from_camera_info(meta["camera_info"])
    T = np.asarray(meta["T_base_camera"], dtype=np.float64)
    n = int(meta["frames"]) if max_frames is None else min(int(meta["frames"]), max_frames)

    def frames() -> Iterator[SimFrame]:
        for i, f in enumerate(replay(path)):
            if i >= n:
                return
            yield f

    return SimSource(world, int(meta["run_seed"]), str(meta["noise"]), K, T, frames(), n)


def frame_messages(
    src: SimSource, color: bool = True, depth_format: str = "raw+zstd", detections: bool = True
) -> Iterator[dict[str, Any]]:
    """The patrol as ``frame`` messages: depth (16UC1), JPEG colour, TF since the last frame, and the
    oracle's detections (same random stream as ``semmap eval``, so results are comparable).

    Depth defaults to raw+zstd (level 1): measured on 640x480 patrol frames, 411 KiB a frame against
    PNG-16's 340 KiB, but 1.6 ms to encode against 15 ms and 0.9 ms to decode against 4.9 ms."""
    world = src.world
    noise = noise_preset(src.noise)
    classes = {o.id: o.kind for o in world.objects if o.detectable}
    distractors = {o.id for o in world.objects if not o.detectable}
    rng = np.random.default_rng([src.seed, 2])
    for f in src.frames:
        det = oracle_detect(f.instance_ids, classes, noise.detector, rng, distractors) if detections else None
        yield FrameMsg(
            f.index,
            f.stamp_ns,
            encode_depth_blob(encode_depth(f.depth_m, "16UC1"), depth_format),
            # The renderer's colour is RGB; OpenCV (and the protocol's JPEG) carry BGR.
            encode_color_blob(cv2.cvtColor(f.color, cv2.COLOR_RGB2BGR))
            if color and f.color is not None and f.color.size
            else None,
            [TFEdge(e.parent, e.child, e.stamp_ns, e.T).to_json() for e in f.tf],
            detections=detections_fields(det) if det is not None else None,
        ).to_json()


def ensure_map(url: str, src: SimSource, api_key: str | None = None, name: str | None = None) -> dict[str, Any]:
    """The building's map on the server, imported (its exact occupancy grid) if it is not there yet."""
    name = name or src.map_name
    found = get_map(url, name, api_key)
    if found is not None:
        return found
    grid = src.world.occupancy()
    with tempfile.TemporaryDirectory() as tmp:
        y = grid.save(Path(tmp) / "map")
        files = {"yaml": ("map.yaml", y.read_bytes()), "image": ("map.pgm", (Path(tmp) / "map.pgm").read_bytes())}
    fields = {"name": name, "description": f"simulated building, seed {src.world.seed}"}
    try:
        created: dict[str, Any] = rest(url, "POST", "/api/v1/maps/import", api_key, files=files, fields=fields)
    except ClientError as exc:
        raise ClientError(f"map {name!r} is not on the server and could not be created (admin key?): {exc}") from exc
    return created
