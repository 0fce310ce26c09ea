"""Recorded simulated runs: one self-describing directory per run, replayable without rendering.

Layout::

    DIR/meta.json            format, version, world seed, noise preset, camera_info, T_base_camera
    DIR/frames/000000.npz    depth_mm uint16 (0 = no reading), instance_ids uint16, color uint8 (H, W, 3),
                             stamp_ns, true_stamp_ns, T_map_camera_true (4, 4),
                             tf_stamps_ns (k,), tf_map_odom (k, 4, 4), tf_odom_base (k, 4, 4)

A frame file is written to a temporary name and renamed, so a crash never leaves a torn frame;
``meta.json`` is written first and its ``frames`` count updated as frames land.
"""

from __future__ import annotations

import json
import os
import zipfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from engine.autolabel import PosedFrame
from engine.camera import CameraIntrinsics
from engine.depth import DepthEncoding, decode_depth, encode_depth
from engine.errors import InputError
from engine.sim.run import SimFrame, SimRun, TFEdge
from engine.tf import TransformBuffer

FORMAT = "semmap-sim-sequence"
VERSION = 1


def _write_meta(out: Path, meta: dict[str, Any]) -> None:
    tmp = out / "meta.json.tmp"
    tmp.write_text(json.dumps(meta, indent=2) + "\n")
    os.replace(tmp, out / "meta.json")


def sequence_meta(run: SimRun, noise_name: str) -> dict[str, Any]:
    """The ``meta.json`` fields that describe a run (without the frame counts)."""
    return {
        "format": FORMAT,
        "version": VERSION,
        "world_seed": run.world.seed,
        "run_seed": run.seed,
        "noise": noise_name,
        "camera_info": run.intrinsics.to_camera_info(),
        "T_base_camera": run.T_base_camera.tolist(),
        "depth_encoding": DepthEncoding.MM_16UC1.value,
    }


def frame_arrays(frame: SimFrame, color: bool = True) -> dict[str, Any]:
    """One frame as the arrays of its ``frames/NNNNNN.npz`` file."""
    k = len(frame.tf) // 2
    arrays = {
        "depth_mm": encode_depth(frame.depth_m, DepthEncoding.MM_16UC1),
        "instance_ids": frame.instance_ids.astype(np.uint16),
        "stamp_ns": np.int64(frame.stamp_ns),
        "true_stamp_ns": np.int64(frame.true_stamp_ns),
        "T_map_camera_true": frame.T_map_camera_true,
        "tf_stamps_ns": np.array([e.stamp_ns for e in frame.tf[0::2]], np.int64).reshape(k),
        "tf_map_odom": np.array([e.T for e in frame.tf[0::2]]).reshape(k, 4, 4),
        "tf_odom_base": np.array([e.T for e in frame.tf[1::2]]).reshape(k, 4, 4),
    }
    if color:
        arrays["color"] = frame.color
    return arrays


def record(
    run: SimRun,
    out_dir: str | Path,
    noise_name: str,
    max_frames: int | None = None,
    color: bool = True,
    progress: Callable[[int, int], None] | None = None,
) -> Path:
    """Render ``run`` and write it to ``out_dir`` (created; refused if it already holds a sequence)."""
    out = Path(out_dir)
    if (out / "meta.json").exists():
        raise InputError(f"{out} already holds a recorded sequence; choose another --out")
    (out / "frames").mkdir(parents=True, exist_ok=True)
    total = run.n_frames if max_frames is None else min(run.n_frames, max_frames)
    meta: dict[str, Any] = {**sequence_meta(run, noise_name), "frames": 0, "frames_planned": total}
    _write_meta(out, meta)
    for frame in run.frames(shade=color, max_frames=total):
        tmp = out / "frames" / f"{frame.index:06d}.tmp.npz"
        np.savez_compressed(tmp, **frame_arrays(frame, color))
        os.replace(tmp, out / "frames" / f"{frame.index:06d}.npz")
        meta["frames"] = frame.index + 1
        if frame.index % 50 == 0 or frame.index + 1 == total:
            _write_meta(out, meta)
        if progress:
            progress(frame.index + 1, total)
    return out


def load_meta(path: str | Path) -> dict[str, Any]:
    p = Path(path) / "meta.json"
    try:
        meta: dict[str, Any] = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: not a recorded sequence ({exc})") from exc
    if meta.get("format") != FORMAT or meta.get("version") != VERSION:
        raise InputError(
            f"{path}: format {meta.get('format')!r} v{meta.get('version')} unsupported; expected {FORMAT} v{VERSION}"
        )
    return meta


def replay(path: str | Path) -> Iterator[SimFrame]:
    """The recorded frames, in order, as :class:`SimFrame` (depth decoded back to metres)."""
    root = Path(path)
    meta = load_meta(root)
    for i in range(int(meta["frames"])):
        f = root / "frames" / f"{i:06d}.npz"
        try:
            z = np.load(f)
        except (OSError, ValueError, zipfile.BadZipFile) as exc:
            raise InputError(f"{f}: unreadable frame ({exc})") from exc
        edges: list[TFEdge] = []
        for s, a, b in zip(z["tf_stamps_ns"], z["tf_map_odom"], z["tf_odom_base"], strict=True):
            edges += [TFEdge("map", "odom", int(s), a), TFEdge("odom", "base_link", int(s), b)]
        ids = z["instance_ids"].astype(np.int32)
        color = z["color"] if "color" in z.files else np.zeros((*ids.shape, 3), np.uint8)
        yield SimFrame(
            i,
            int(z["stamp_ns"]),
            int(z["true_stamp_ns"]),
            color,
            decode_depth(z["depth_mm"], DepthEncoding.MM_16UC1),
            ids,
            z["T_map_camera_true"],
            edges,
        )


def posed_frames(path: str | Path) -> tuple[int, Iterator[PosedFrame]]:
    """The recorded frames as a robot's recording: colour, depth, and the camera's pose looked up in the
    recorded TF (map -> odom -> base_link, then ``T_base_camera``) at each frame's stamp, as the service would
    have it (never the simulator's true pose). Returns the frame count and the frames."""
    meta = load_meta(path)
    K = CameraIntrinsics.from_camera_info(meta["camera_info"])
    T_base_camera = np.asarray(meta["T_base_camera"], dtype=np.float64)
    first = Path(path) / "frames" / "000000.npz"
    if first.is_file():
        with np.load(first) as z:
            if "color" not in z.files:
                raise InputError(f"{path}: recorded without colour (--no-color); labels need colour images")

    def frames() -> Iterator[PosedFrame]:
        tf = TransformBuffer(cache_ns=30_000_000_000)
        tf.add("base_link", "camera", 0, T_base_camera, static=True)
        for f in replay(path):
            for e in f.tf:
                tf.add(e.parent, e.child, e.stamp_ns, e.T)
            if tf.can_transform("map", "camera", f.stamp_ns):
                yield PosedFrame(f.index, f.stamp_ns, f.color, f.depth_m, tf.lookup("map", "camera", f.stamp_ns), K)

    return int(meta["frames"]), frames()
