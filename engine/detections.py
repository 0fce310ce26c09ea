"""Detections: what the detector says about one frame, one row per instance."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from engine.classes import CLASSES
from engine.errors import InputError

F32 = NDArray[np.float32]


@dataclass(frozen=True, eq=False)
class Detections:
    """Instances found in one image.

    - ``class_names``: (n,) class per instance, each one of :data:`engine.classes.CLASSES`.
    - ``scores``: float32 (n,) in [0, 1].
    - ``xyxy``: float32 (n, 4) pixel boxes ``[x0, y0, x1, y1]`` (x1/y1 exclusive).
    - ``masks``: bool (n, H, W) at the image's resolution.
    """

    class_names: tuple[str, ...]
    scores: F32
    xyxy: F32
    masks: NDArray[np.bool_]

    def __post_init__(self) -> None:
        n = len(self.class_names)
        if self.masks.ndim != 3 or self.masks.dtype != np.bool_:
            raise InputError(f"masks: expected bool (n, H, W), got {self.masks.dtype} {self.masks.shape}")
        if self.masks.shape[0] != n or self.scores.shape != (n,) or self.xyxy.shape != (n, 4):
            raise InputError(
                f"detections disagree on n: {n} classes, scores {self.scores.shape}, "
                f"xyxy {self.xyxy.shape}, masks {self.masks.shape}"
            )
        if n and (not np.all(np.isfinite(self.scores)) or self.scores.min() < 0 or self.scores.max() > 1):
            raise InputError(f"scores must be finite and in [0, 1], got {self.scores.tolist()}")
        if n and not np.all(np.isfinite(self.xyxy)):
            raise InputError("xyxy contains NaN or Inf")
        bad = [c for c in self.class_names if c not in CLASSES]
        if bad:
            raise InputError(f"unknown classes {sorted(set(bad))}; known classes: {', '.join(CLASSES)}")

    @classmethod
    def from_masks(cls, class_names: Sequence[str], scores: ArrayLike, masks: ArrayLike) -> Detections:
        """Detections whose boxes are the masks' bounding boxes."""
        m = np.asarray(masks)
        if m.ndim == 2:
            m = m[None]
        if m.ndim != 3:
            raise InputError(f"masks: expected (n, H, W), got shape {m.shape}")
        m = m.astype(bool, copy=False)
        boxes = np.zeros((len(m), 4), dtype=np.float32)
        for i, mask in enumerate(m):
            x, y, w, h = cv2.boundingRect(mask.view(np.uint8))
            boxes[i] = (x, y, x + w, y + h)
        return cls(tuple(class_names), np.asarray(scores, dtype=np.float32).reshape(-1), boxes, m)

    @classmethod
    def empty(cls, height: int, width: int) -> Detections:
        return cls((), np.zeros(0, np.float32), np.zeros((0, 4), np.float32), np.zeros((0, height, width), bool))

    def __len__(self) -> int:
        return len(self.class_names)

    def __getitem__(self, index: int | slice | Sequence[int] | NDArray[np.intp]) -> Detections:
        idx = np.atleast_1d(np.arange(len(self))[index])
        return Detections(tuple(self.class_names[i] for i in idx), self.scores[idx], self.xyxy[idx], self.masks[idx])
