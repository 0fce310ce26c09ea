"""The pose is the TF chain interpolated at the image stamp, not the latest TF.

The bag is built so that the two differ (by construction): its /tf samples are resampled 5 ms off the
image stamps (no sample lies on an image stamp, so only interpolation is exact), and every image is
recorded 80 ms after its stamp (a transport delay: the latest TF received by then is 80 ms newer
than the image). The patrol is noise-free, so the true camera pose of every image is known.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from rosbags.highlevel import AnyReader

from app.ros import RosBag, replay_offline, stamp_ns, tf_samples, typestore
from engine.pipeline import map_frame
from engine.registration import Landmark, Registrar
from engine.sim.sequence import replay
from engine.transforms import F64
from tests.ros.bags import DEPTH_RAW, BagSpec, write_sequence_bag
from tests.ros.helpers import engine_direct

MS = 1_000_000
SPEC = BagSpec(tf_offset_ns=5 * MS, image_delay_ns=80 * MS)
BOUND_M = 0.001


def _latest_and_nearest_poses(bag_path: Path) -> tuple[dict[int, F64], dict[int, F64]]:
    """What a latest-TF implementation (the paper's ``lookupTransform(..., Time(0))`` when the image
    is processed) and a nearest-sample one would use, read from the same bag in recorded order."""
    latest: dict[str, tuple[str, F64]] = {}
    samples: dict[str, list[tuple[int, str, F64]]] = {}
    static: dict[str, tuple[str, F64]] = {}
    depth_stamps: list[int] = []
    out_latest: dict[int, F64] = {}
    with AnyReader([bag_path], default_typestore=typestore()) as reader:
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic in ("/tf", "/tf_static"):
                for s in tf_samples(msg, static=conn.topic == "/tf_static"):
                    (static if s.static else latest)[s.child] = (s.parent, s.T)
                    if not s.static:
                        samples.setdefault(s.child, []).append((s.stamp_ns, s.parent, s.T))
            elif conn.topic == DEPTH_RAW:
                st = stamp_ns(msg.header)
                depth_stamps.append(st)
                if latest:
                    out_latest[st] = _chain({**static, **latest})
    out_nearest = {}
    for st in depth_stamps:
        nearest = {c: min(v, key=lambda x: abs(x[0] - st))[1:] for c, v in samples.items()}
        out_nearest[st] = _chain({**static, **nearest})
    return out_latest, out_nearest


def _chain(edges: dict[str, tuple[str, F64]]) -> F64:
    frame, T = "camera_color_optical_frame", np.eye(4)
    while frame != "map":
        parent, T_parent_frame = edges[frame]
        T = T_parent_frame @ T
        frame = parent
    return T


def _err(T: F64, truth: F64) -> float:
    return float(np.linalg.norm(T[:3, 3] - truth[:3, 3]))


def _map_with(poses: dict[int, F64], bag_path: Path) -> list[Landmark]:
    reg = Registrar()
    with RosBag(bag_path) as bag:
        for f in bag.frames():
            if f.stamp_ns in poses and f.detections is not None:
                map_frame(reg, f.detections, f.depth_m, bag.intrinsics, poses[f.stamp_ns], f.stamp_ns)
    return reg.landmarks()


def _max_centre_shift(a: list[Landmark], b: list[Landmark]) -> float:
    if len(a) != len(b) or [x.class_name for x in a] != [y.class_name for y in b]:
        return float("inf")
    return max(
        float(np.hypot(x.footprint.cx - y.footprint.cx, x.footprint.cy - y.footprint.cy))
        for x, y in zip(a, b, strict=True)
    )


def test_pose_is_interpolated_at_the_image_stamp_not_the_latest_tf(still_sequence: Path, tmp_path: Path) -> None:
    truth = {f.stamp_ns: f.T_map_camera_true for f in replay(still_sequence)}
    bag_path = write_sequence_bag(still_sequence, tmp_path / "offset", SPEC)
    with RosBag(bag_path) as bag:
        result = replay_offline(bag, occupancy=False)
    # the first image precedes the first (offset) TF sample: it has no pose and is dropped, not guessed
    assert result.summary.frames_used == len(truth) - 1
    assert result.summary.dropped == {"no_tf_at_stamp": 1}
    ours = {st: T for st, T in result.poses}
    errors = [_err(T, truth[st]) for st, T in ours.items()]
    assert max(errors) < BOUND_M  # measured: 0 (constant-velocity segments, lerp of lerps)

    latest, nearest = _latest_and_nearest_poses(bag_path)
    moving = [st for st in ours if _err(truth[st], truth[min(truth)]) > 0.05]  # the robot has left its start
    assert len(moving) >= 30
    latest_err = [_err(latest[st], truth[st]) for st in moving]
    nearest_err = [_err(nearest[st], truth[st]) for st in moving]
    # Either shortcut fails the bound the interpolated pose meets, on every moving frame.
    assert min(latest_err) > 10 * BOUND_M  # the last image: TF in the bag ends soon after it
    assert float(np.median(latest_err)) > 50 * BOUND_M  # 80 ms at 0.8 m/s: 6 cm
    assert min(nearest_err) > 2 * BOUND_M  # 5 ms at 0.8 m/s: 4 mm
    # ... and it shows in the map: interpolated poses give the engine-direct landmarks, latest TF does not.
    direct = engine_direct(still_sequence, first=1).landmarks()  # the same 39 frames
    assert len(direct) >= 2
    assert _max_centre_shift(result.landmarks, direct) < BOUND_M
    stale = _map_with({st: latest[st] for st in ours}, bag_path)
    assert _max_centre_shift(stale, direct) > 0.02
    report: dict[str, Any] = {
        "interp_max_mm": max(errors) * 1e3,
        "latest_min_mm": min(latest_err) * 1e3,
        "latest_median_mm": float(np.median(latest_err)) * 1e3,
        "replay_shift_m": _max_centre_shift(result.landmarks, direct),
        "landmarks": len(direct),
        "nearest_min_mm": min(nearest_err) * 1e3,
        "stale_shift_m": _max_centre_shift(stale, direct),
    }
    print(report)
