"""Sensor, pose and detector noise for the simulator, on by default, each switchable.

Presets: ``none`` (exact), ``default`` (an Astra-like camera, a decent SLAM, a good detector) and
``harsh`` (about three times worse everywhere).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from engine.classes import CLASSES
from engine.detections import Detections
from engine.errors import InputError
from engine.sim.robot import TFNoise


@dataclass(frozen=True)
class DepthNoise:
    sigma_k: float = 0.0015
    """Depth sigma = sigma_k * z^2 metres (Kinect/Astra-like)."""
    flying_fraction: float = 0.5
    """Fraction of depth-edge pixels replaced by a mix of foreground and background."""
    missing_fraction: float = 0.01
    """Random missing returns."""


@dataclass(frozen=True)
class DetectorNoise:
    miss_rate: float = 0.08
    false_positives_per_frame: float = 0.05
    mask_jitter_px: int = 2
    """Masks grow or shrink by up to this many pixels (at 640x480)."""
    confusion_rate: float = 0.01
    min_pixels: int = 400
    """Instances smaller than this (at 640x480) are not detected."""


@dataclass(frozen=True)
class NoiseConfig:
    depth: DepthNoise | None = field(default_factory=DepthNoise)
    tf: TFNoise | None = field(default_factory=TFNoise)
    detector: DetectorNoise = field(default_factory=DetectorNoise)


PRESETS: dict[str, NoiseConfig] = {
    "none": NoiseConfig(
        None, None, DetectorNoise(miss_rate=0.0, false_positives_per_frame=0.0, mask_jitter_px=0, confusion_rate=0.0)
    ),
    "default": NoiseConfig(),
    "harsh": NoiseConfig(
        DepthNoise(sigma_k=0.004, flying_fraction=1.0, missing_fraction=0.05),
        TFNoise(
            odom_trans_rel=0.05,
            odom_rot_rel=0.03,
            slam_period_s=4.0,
            slam_sigma_m=0.05,
            slam_sigma_rad=0.01,
            stamp_jitter_s=0.015,
        ),
        DetectorNoise(miss_rate=0.25, false_positives_per_frame=0.2, mask_jitter_px=4, confusion_rate=0.04),
    ),
}


def noise_preset(name: str) -> NoiseConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise InputError(f"unknown noise preset {name!r}; expected one of: {', '.join(PRESETS)}") from None


def corrupt_depth(depth: NDArray[np.float32], cfg: DepthNoise | None, rng: np.random.Generator) -> NDArray[np.float32]:
    """Depth with distance-dependent noise, flying pixels at edges and missing returns."""
    if cfg is None:
        return depth
    d = depth.copy()
    valid = d > 0
    d[valid] += (rng.standard_normal(int(valid.sum())) * cfg.sigma_k * d[valid] ** 2).astype(np.float32)
    if cfg.flying_fraction > 0:
        hi = cv2.dilate(depth, np.ones((3, 3), np.uint8))
        edge = valid & (hi - depth > 0.2)
        pick = edge & (rng.random(d.shape) < cfg.flying_fraction)
        mix = rng.random(int(pick.sum())).astype(np.float32)
        d[pick] = depth[pick] * (1 - mix) + hi[pick] * mix
    if cfg.missing_fraction > 0:
        d[rng.random(d.shape) < cfg.missing_fraction] = 0.0
    d[d < 0] = 0.0
    return d


def oracle_detect(
    instance_ids: NDArray[np.int32],
    classes: dict[int, str],
    cfg: DetectorNoise,
    rng: np.random.Generator,
    distractors: set[int] | None = None,
) -> Detections:
    """Ground-truth instance masks passed through the detector noise model.

    ``classes`` maps detectable instance id -> class name; ``distractors`` are ids a false positive
    may land on (a plant pot taken for a bin).
    """
    H, W = instance_ids.shape
    scale = (H * W) / (640 * 480)
    min_px = max(int(cfg.min_pixels * scale), 20)
    jitter = round(cfg.mask_jitter_px * (W / 640))
    ids, counts = np.unique(instance_ids, return_counts=True)
    names: list[str] = []
    masks: list[NDArray[np.bool_]] = []
    scores: list[float] = []
    for inst, n in zip(ids.tolist(), counts.tolist(), strict=True):
        name = classes.get(inst)
        if name is None or n < min_px or rng.random() < cfg.miss_rate:
            continue
        mask = instance_ids == inst
        if jitter > 0:
            k = int(rng.integers(-jitter, jitter + 1))
            if k:
                op = cv2.dilate if k > 0 else cv2.erode
                mask = op(mask.view(np.uint8), np.ones((2 * abs(k) + 1,) * 2, np.uint8)).view(bool)
        if rng.random() < cfg.confusion_rate:
            name = str(rng.choice([c for c in CLASSES if c != name]))
        if mask.any():
            names.append(name)
            masks.append(mask)
            scores.append(float(rng.uniform(0.55, 0.97)))
    if cfg.false_positives_per_frame > 0 and rng.random() < cfg.false_positives_per_frame:
        seen = [
            i
            for i, n in zip(ids.tolist(), counts.tolist(), strict=True)
            if distractors and i in distractors and n >= min_px
        ]
        if seen:
            mask = instance_ids == int(rng.choice(seen))
        else:  # a blob on whatever is there (a poster taken for an evacuation box)
            mask = np.zeros((H, W), np.uint8)
            c = (int(rng.integers(W // 8, W - W // 8)), int(rng.integers(H // 8, H - H // 8)))
            axes = (int(rng.integers(W // 40, W // 10)), int(rng.integers(H // 30, H // 8)))
            cv2.ellipse(mask, c, axes, float(rng.uniform(0, 180)), 0, 360, 1, -1)
            mask = mask.view(bool)
        names.append(str(rng.choice(CLASSES)))
        masks.append(mask)
        scores.append(float(rng.uniform(0.3, 0.7)))
    if not masks:
        return Detections.empty(H, W)
    return Detections.from_masks(names, np.asarray(scores, np.float32), np.stack(masks))
