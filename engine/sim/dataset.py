"""Training data for the detector: an Ultralytics YOLO-seg dataset rendered from simulated patrols.

Layout (what ``ultralytics`` reads)::

    OUT/data.yaml                 path, train, val, names {0: door, ...}
    OUT/images/{train,val}/*.jpg  colour frames (640x480 by default)
    OUT/labels/{train,val}/*.txt  one line per instance: class x1 y1 x2 y2 ... (polygon, normalised 0-1)
    OUT/manifest.json             which building seeds went to which split, counts per class

Train and validation frames come from different buildings, so validation buildings are unseen.
Polygons are the outer contours of the ground-truth instance masks; an instance seen in pieces keeps
every piece, joined into one polygon (see :func:`mask_polygon`).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from engine.classes import CLASSES
from engine.detect.dataset import mask_polygon
from engine.errors import InputError
from engine.sim.render import Renderer
from engine.sim.robot import RobotConfig, T_from_xyyaw, patrol
from engine.sim.world import generate_world


def _views_with_objects(world: Any, poses: NDArray[np.float64], n: int, rng: np.random.Generator) -> list[int]:
    """Patrol indices whose view cone (60 degrees, 6 m) holds the most non-door objects, plus 10 % at random."""
    cand = rng.choice(len(poses), size=min(len(poses), 8 * n), replace=False)
    centres = np.array([g.position[:2] for g in world.ground_truth() if g.class_name != "door"]).reshape(-1, 2)
    scores = []
    for k in cand:
        x, y, yaw = poses[k]
        d = centres - (x, y)
        dist = np.hypot(d[:, 0], d[:, 1])
        bearing = np.abs((np.arctan2(d[:, 1], d[:, 0]) - yaw + np.pi) % (2 * np.pi) - np.pi)
        scores.append(int(np.count_nonzero((dist < 6.0) & (dist > 0.5) & (bearing < np.radians(30)))) + rng.random())
    order = [int(cand[i]) for i in np.argsort(scores)[::-1]]
    n_random = n // 10
    best = order[: n - n_random]
    # The random tenth is drawn from the views not already chosen, so no image name repeats.
    rest = np.setdiff1d(np.arange(len(poses)), best)
    extra: list[int] = [int(k) for k in rng.choice(rest, size=min(n_random, len(rest)), replace=False)]
    return sorted(best + extra)


def export_yolo_seg(
    out_dir: str | Path,
    n_images: int,
    val_fraction: float = 0.2,
    images_per_building: int = 60,
    first_seed: int = 1000,
    width: int = 640,
    height: int = 480,
    min_pixels: int = 150,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Write ``n_images`` frames with polygon labels; returns the manifest."""
    if n_images < 2:
        raise InputError(f"--images must be at least 2, got {n_images}")
    if not 0.0 < val_fraction < 1.0:
        raise InputError(f"val_fraction must be in (0, 1), got {val_fraction}")
    out = Path(out_dir)
    if (out / "data.yaml").exists():
        raise InputError(f"{out} already holds a dataset; choose another --out")
    n_val = max(1, round(n_images * val_fraction))
    n_train = n_images - n_val
    robot = RobotConfig(width=width, height=height)
    K = robot.intrinsics()
    T_bc = robot.T_base_camera()
    manifest: dict[str, Any] = {"splits": {}, "instances": dict.fromkeys(CLASSES, 0), "images": 0}
    done = 0
    seed = first_seed
    for split, count in (("train", n_train), ("val", n_val)):
        (out / "images" / split).mkdir(parents=True, exist_ok=True)
        (out / "labels" / split).mkdir(parents=True, exist_ok=True)
        seeds: list[int] = []
        written = 0
        while written < count:
            world = generate_world(seed)
            seeds.append(seed)
            rng = np.random.default_rng([seed, 3])
            renderer = Renderer(world)
            classes = {o.id: CLASSES.index(o.kind) for o in world.objects if o.detectable}
            _, poses = patrol(world, robot)
            take = min(images_per_building, count - written)
            for k in _views_with_objects(world, poses, take, rng):
                x, y, yaw = poses[k]
                # A little extra variety: head sway, mast height and pitch as different robots have.
                T = T_from_xyyaw(float(x), float(y), float(yaw + rng.normal(0, 0.25)))
                T_bc_k = T_bc.copy()
                T_bc_k[2, 3] += rng.uniform(-0.2, 0.2)
                view = renderer.render(K, T @ T_bc_k)
                color = np.clip(view.color.astype(np.float32) * rng.uniform(0.75, 1.2), 0, 255).astype(np.uint8)
                name = f"b{seed}_{int(k):06d}"
                lines = []
                ids, counts = np.unique(view.instance_ids, return_counts=True)
                for inst, n in zip(ids.tolist(), counts.tolist(), strict=True):
                    if inst not in classes or n < min_pixels:
                        continue
                    poly = mask_polygon(view.instance_ids == inst)
                    if poly is None:
                        continue
                    norm = poly / [width, height]
                    lines.append(f"{classes[inst]} " + " ".join(f"{v:.5f}" for v in norm.ravel()))
                    manifest["instances"][CLASSES[classes[inst]]] += 1
                cv2.imwrite(str(out / "images" / split / f"{name}.jpg"), cv2.cvtColor(color, cv2.COLOR_RGB2BGR))
                (out / "labels" / split / f"{name}.txt").write_text("\n".join(lines) + ("\n" if lines else ""))
                written += 1
                done += 1
                if progress:
                    progress(done, n_images)
            seed += 1
        manifest["splits"][split] = {"images": written, "building_seeds": seeds}
    manifest["images"] = done
    names = "\n".join(f"  {i}: {c}" for i, c in enumerate(CLASSES))
    (out / "data.yaml").write_text(f"path: {out.resolve()}\ntrain: images/train\nval: images/val\nnames:\n{names}\n")
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest
