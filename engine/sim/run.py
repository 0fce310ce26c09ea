"""A simulated run: the robot patrols a world and produces frames and TF as a real robot would."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from engine.camera import CameraIntrinsics
from engine.depth import decode_depth, encode_depth
from engine.sim.noise import NoiseConfig, corrupt_depth
from engine.sim.render import Renderer
from engine.sim.robot import NS, RobotConfig, T_from_xyyaw, patrol, tf_chain
from engine.sim.world import World
from engine.transforms import F64


@dataclass(frozen=True)
class TFEdge:
    parent: str
    child: str
    stamp_ns: int
    T: F64


@dataclass(frozen=True, eq=False)
class SimFrame:
    """One camera frame: what the robot sends (stamp, colour, depth, TF) plus the truth behind it.

    ``stamp_ns`` is the image stamp as the driver reports it (jittered); ``true_stamp_ns`` the capture
    time. ``tf`` holds the dynamic TF samples published since the previous frame.
    """

    index: int
    stamp_ns: int
    true_stamp_ns: int
    color: NDArray[np.uint8]
    depth_m: NDArray[np.float32]
    instance_ids: NDArray[np.int32]
    T_map_camera_true: F64
    tf: list[TFEdge] = field(default_factory=list)


@dataclass
class SimRun:
    world: World
    robot: RobotConfig
    noise: NoiseConfig
    seed: int
    intrinsics: CameraIntrinsics
    T_base_camera: F64
    stamps_ns: NDArray[np.int64]
    poses: NDArray[np.float64]

    @property
    def n_frames(self) -> int:
        return (len(self.stamps_ns) - 1) // self.robot.tf_per_frame + 1

    def frames(self, shade: bool = True, max_frames: int | None = None) -> Iterator[SimFrame]:
        rng = np.random.default_rng([self.seed, 1])
        T_map_odom, T_odom_base = tf_chain(self.stamps_ns, self.poses, self.noise.tf, rng)
        renderer = Renderer(self.world)
        K = self.intrinsics
        per = self.robot.tf_per_frame
        jitter = self.noise.tf.stamp_jitter_s if self.noise.tf else 0.0
        published = 0
        n = self.n_frames if max_frames is None else min(self.n_frames, max_frames)
        for i in range(n):
            k = i * per
            t_true = int(self.stamps_ns[k])
            x, y, yaw = (float(v) for v in self.poses[k])
            T_true = T_from_xyyaw(x, y, yaw) @ self.T_base_camera
            view = renderer.render(K, T_true, shade)
            # An Astra-like 16UC1 sensor: millimetre steps, readings in [0.2, 8] m.
            depth = decode_depth(encode_depth(corrupt_depth(view.depth_m, self.noise.depth, rng), "16UC1"), "16UC1")
            upto = min(k + 3, len(self.stamps_ns))  # TF runs a little ahead of the image
            edges = []
            for j in range(published, upto):
                s = int(self.stamps_ns[j])
                edges.append(TFEdge("map", "odom", s, T_map_odom[j]))
                edges.append(TFEdge("odom", "base_link", s, T_odom_base[j]))
            published = upto
            stamp = t_true + round(rng.normal(0.0, jitter) * NS) if jitter else t_true
            stamp = int(np.clip(stamp, self.stamps_ns[0], self.stamps_ns[upto - 1]))
            yield SimFrame(i, stamp, t_true, view.color, depth, view.instance_ids, T_true, edges)


def make_run(world: World, robot: RobotConfig, noise: NoiseConfig, seed: int) -> SimRun:
    stamps, poses = patrol(world, robot)
    return SimRun(world, robot, noise, seed, robot.intrinsics(), robot.T_base_camera(), stamps, poses)
