"""Sliced inference: the frame once whole, then in overlapping tiles, each at the model's input size.

At 320 px a 640x480 frame is halved: an extinguisher 14 px wide at the end of a corridor reaches the model 7 px
wide, under one cell of its stride-8 grid and two of its mask prototypes. A tile of 0.6 of the frame's side
(384x288) reaches the model at 320/384 = 0.83 of its size instead of 0.5, so small objects arrive 1.67x larger
and their masks are drawn on a prototype grid 1.67x finer. With ``grid`` tiles per side (2: four tiles, 128 px of
overlap) the detector runs ``1 + grid**2`` times per frame.

The tiles only add objects the whole frame sees badly, so the merge keeps from a tile only detections that:

- lie whole inside it: a box within ``margin`` px of a tile edge that is not the frame's edge is a piece of
  something cut by the tile, and is dropped;
- are small: a box whose longer side is ``max_side`` frame px or more is left to the whole-frame pass, which saw it
  at the scale the model was trained on.

A small whole-frame detection that overlaps a kept tile detection of its class (box IoU above ``iou``) gives way
to it: the tile's mask is the finer one, and it takes the higher of the two scores. Then same-class NMS at ``iou``
removes the copies that overlapping tiles found of one object, best score first.

Measured on the 300 validation frames of ``out/dataset2`` (unseen buildings) with the shipped MS-YOLO, semmap's mask
AP50 0.790 -> 0.834 (FP32), small objects 0.358 -> 0.532, at 5.5x the time per frame (the model card's "Metrics";
the defaults were chosen on 301 frames of other buildings with ``python -m models.sweep_slicing``).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from engine.detect.onnx_detector import box_iou_batch, nms_class_aware
from engine.detections import Detections
from engine.errors import InputError

Window = tuple[int, int, int, int]  # x, y, width, height in frame pixels


@dataclass(frozen=True)
class Slicing:
    """How to tile a frame (see the module's text). ``grid`` tiles per side, each ``tile`` of the frame's side."""

    grid: int = 2
    tile: float = 0.6
    max_side: float = 160.0
    margin: float = 2.0
    iou: float = 0.5

    def __post_init__(self) -> None:
        if not 1 <= self.grid <= 8:
            raise InputError(f"slicing: grid must be 1-8 tiles per side, got {self.grid}")
        if not 0.1 <= self.tile < 1.0:
            raise InputError(f"slicing: tile must be in [0.1, 1) of the frame's side, got {self.tile}")
        if self.grid * self.tile < 1.0:
            raise InputError(f"slicing: {self.grid} tiles of {self.tile} leave gaps; grid x tile must be >= 1")
        if self.max_side <= 0 or self.margin < 0 or not 0.0 < self.iou <= 1.0:
            raise InputError(f"slicing: max_side > 0, margin >= 0 and iou in (0, 1] needed, got {self}")

    @property
    def spec(self) -> str:
        """The short form :meth:`parse` reads, e.g. ``2x0.6``."""
        return f"{self.grid}x{self.tile:g}"

    @property
    def passes(self) -> int:
        """Detector runs per frame: the whole frame and every tile."""
        return 1 + self.grid**2

    @classmethod
    def parse(cls, spec: str | None) -> Slicing | None:
        """``off`` (or empty/None): no slicing; ``GRIDxTILE``, e.g. ``2x0.6``: that many tiles per side, each that
        share of the frame's side; ``on``: the default, 2x0.6."""
        s = (spec or "").strip().lower()
        if s in ("", "off", "none", "0"):
            return None
        if s == "on":
            return cls()
        m = re.fullmatch(r"(\d+)x(\d*\.?\d+)", s)
        if not m:
            raise InputError(f"slicing: expected 'off', 'on' or GRIDxTILE such as '2x0.6', got {spec!r}")
        return cls(grid=int(m.group(1)), tile=float(m.group(2)))

    def windows(self, height: int, width: int) -> list[Window]:
        """The tiles of a ``height`` x ``width`` frame, row by row, evenly spread from edge to edge."""
        tw, th = max(1, round(width * self.tile)), max(1, round(height * self.tile))
        xs = np.linspace(0, width - tw, self.grid).round().astype(int)
        ys = np.linspace(0, height - th, self.grid).round().astype(int)
        return [(int(x), int(y), tw, th) for y in ys for x in xs]

    def kept_in_tile(self, xyxy: NDArray[np.float32], window: Window, height: int, width: int) -> NDArray[np.bool_]:
        """(n,) which of a tile's boxes (tile pixels) lie whole inside it and are small enough to keep."""
        x, y, tw, th = window
        ok = np.ones(len(xyxy), dtype=bool)
        if x > 0:
            ok &= xyxy[:, 0] > self.margin
        if y > 0:
            ok &= xyxy[:, 1] > self.margin
        if x + tw < width:
            ok &= xyxy[:, 2] < tw - self.margin
        if y + th < height:
            ok &= xyxy[:, 3] < th - self.margin
        return ok & self.small(xyxy)

    def small(self, xyxy: NDArray[np.float32]) -> NDArray[np.bool_]:
        """(n,) which boxes are shorter than ``max_side`` on their longer side: the tiles' business."""
        return np.asarray(np.maximum(xyxy[:, 2] - xyxy[:, 0], xyxy[:, 3] - xyxy[:, 1]) < self.max_side)

    def merge(self, full: Detections, tiles: Sequence[tuple[Window, Detections]], max_det: int = 100) -> Detections:
        """One frame's detections from the whole-frame pass and the tiles' (see the module's text), best first."""
        height, width = full.masks.shape[1:]
        names = list(full.class_names)
        scores, boxes, masks = [full.scores], [full.xyxy], [full.masks]
        for window, det in tiles:
            if det.masks.shape[1:] != (window[3], window[2]):
                raise InputError(f"slicing: tile {window} has masks of shape {det.masks.shape[1:]}")
            idx = np.flatnonzero(self.kept_in_tile(det.xyxy, window, height, width))
            if not len(idx):
                continue
            x, y, tw, th = window
            pasted = np.zeros((len(idx), height, width), dtype=bool)
            pasted[:, y:y + th, x:x + tw] = det.masks[idx]
            names += [det.class_names[i] for i in idx]
            scores.append(det.scores[idx])
            boxes.append(det.xyxy[idx] + np.array([x, y, x, y], dtype=np.float32))
            masks.append(pasted)
        score = np.concatenate(scores).astype(np.float32)
        box = np.concatenate(boxes).astype(np.float32)
        mask = np.concatenate(masks)
        nf = len(full)
        labels = sorted(set(names))
        cid = np.array([labels.index(n) for n in names], dtype=np.intp)
        alive = np.ones(len(names), dtype=bool)
        if nf and len(names) > nf:  # small whole-frame detections give way to the tiles' finer view of them
            iou = box_iou_batch(box[:nf], box[nf:])
            hit = (iou > self.iou) & (cid[:nf, None] == cid[None, nf:]) & self.small(box[:nf])[:, None]
            for i in np.flatnonzero(hit.any(axis=1)):
                j = nf + int(np.argmax(np.where(hit[i], iou[i], -1.0)))
                score[j] = max(score[j], score[i])
                alive[i] = False
        live = np.flatnonzero(alive)
        keep = live[nms_class_aware(box[live], score[live], cid[live], self.iou)][:max_det]
        return Detections(tuple(names[i] for i in keep), score[keep], box[keep], mask[keep])

