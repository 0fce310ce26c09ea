"""The ONNX instance-segmentation detector: colour image in, :class:`engine.detections.Detections` out.

Runs an ultralytics-style YOLOv8-seg export (MS-YOLO or YOLOv8n-seg, FP32 or INT8 QDQ) with
onnxruntime only: no torch, no ultralytics. The model has one float32 input ``(1, 3, S, S)`` (RGB,
0-1, letterboxed with grey 114 like ultralytics) and two outputs:

- ``output0`` (1, 4 + nc + nm, A): per anchor ``cx, cy, w, h`` in input pixels, ``nc`` class scores
  (already sigmoid), ``nm`` mask coefficients;
- ``output1`` (1, nm, S/4, S/4): mask prototypes.

Class names and the input size come from the model's metadata (``names`` / ``imgsz`` as ultralytics
writes them, or the ``semmap_classes`` / ``semmap_imgsz`` JSON keys that ``semmap model export`` adds).
"""

from __future__ import annotations

import ast
import functools
import json
import logging
import os
import platform
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from numpy.typing import NDArray

from engine.classes import canonical_class
from engine.detections import Detections
from engine.errors import InputError, ModelError
from engine.registration.config import parse_confirm_rule

if TYPE_CHECKING:
    from engine.detect.slicing import Slicing

F32 = NDArray[np.float32]


@dataclass(frozen=True)
class Letterbox:
    """How an image was fitted into the square model input: ``input = image * scale + (pad_x, pad_y)``."""

    scale: float
    pad_x: int
    pad_y: int
    width: int  # the original image's size
    height: int


def letterbox(image: NDArray[np.uint8], size: int) -> tuple[NDArray[np.uint8], Letterbox]:
    """Resize ``image`` (H, W, 3) keeping its aspect ratio and pad it to (size, size) with grey 114.

    Same arithmetic as ultralytics' ``LetterBox(auto=False)`` so a model sees what it was validated on.
    """
    h, w = image.shape[:2]
    r = min(size / h, size / w)
    nw, nh = round(w * r), round(h * r)
    dw, dh = (size - nw) / 2, (size - nh) / 2
    top, bottom = round(dh - 0.1), round(dh + 0.1)
    left, right = round(dw - 0.1), round(dw + 0.1)
    resized = image if (nw, nh) == (w, h) else cv2.resize(image, (nw, nh), interpolation=cv2.INTER_LINEAR)
    out = cv2.copyMakeBorder(resized, top, bottom, left, right, cv2.BORDER_CONSTANT, value=(114, 114, 114))
    return np.asarray(out, dtype=np.uint8), Letterbox(r, left, top, w, h)


def xywh_to_xyxy(xywh: F32) -> F32:
    """(n, 4) centre-size boxes to (n, 4) corner boxes."""
    out = np.empty_like(xywh)
    half = xywh[:, 2:4] / 2
    out[:, :2] = xywh[:, :2] - half
    out[:, 2:] = xywh[:, :2] + half
    return out


def box_iou_batch(a: F32, b: F32) -> F32:
    """IoU of every box in ``a`` (N, 4) with every box in ``b`` (M, 4), xyxy: (N, M)."""
    area_a = np.clip(a[:, 2] - a[:, 0], 0, None) * np.clip(a[:, 3] - a[:, 1], 0, None)
    area_b = np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=2)
    union = area_a[:, None] + area_b[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0).astype(np.float32)


def nms_class_aware(xyxy: F32, scores: F32, class_ids: NDArray[np.intp], iou: float) -> NDArray[np.intp]:
    """Greedy non-maximum suppression within each class; indices kept, best score first.

    A box is dropped when it overlaps a higher-scoring box **of the same class** by more than ``iou``;
    boxes of different classes never suppress each other.
    """
    order = np.argsort(-scores, kind="stable")
    keep: list[int] = []
    suppressed = np.zeros(len(order), dtype=bool)
    ious = box_iou_batch(xyxy[order], xyxy[order])
    same = class_ids[order][:, None] == class_ids[order][None, :]
    for i in range(len(order)):
        if suppressed[i]:
            continue
        keep.append(int(order[i]))
        suppressed |= (ious[i] > iou) & same[i]
    return np.asarray(keep, dtype=np.intp)


def masks_from_prototypes(
    coefficients: F32,
    prototypes: F32,
    xyxy_input: F32,
    lb: Letterbox,
    input_size: int,
    class_ids: NDArray[np.intp] | None = None,
) -> NDArray[np.bool_]:
    """Instance masks at the original image's resolution.

    ``coefficients`` (n, nm) times ``prototypes`` (nm, Hp, Wp) gives mask logits on the model input's
    grid; each is cut to the un-padded image area, resized (bilinear) to (height, width), thresholded at
    logit 0 (probability 0.5) and cropped to its box (``xyxy_input`` (n, 4), model-input pixels), as
    ultralytics does. Returns bool (n, height, width).

    ``class_ids`` (n,): masks of one class become exclusive, each pixel kept only by the detection whose box holds
    it with the highest logit (the lower index on a tie). Two objects side by side are each seen in a mask of its
    own plus one that spans both; without this, every mask also holds a fifth to a half of the neighbour, and the
    points of both become one landmark.
    """
    n = len(coefficients)
    out = np.zeros((n, lb.height, lb.width), dtype=bool)
    if n == 0:
        return out
    nm, hp, wp = prototypes.shape
    logits = (coefficients @ prototypes.reshape(nm, -1)).reshape(n, hp, wp)
    down = hp / input_size
    # the image's area on the prototype grid
    x0 = lb.pad_x * down
    y0 = lb.pad_y * down
    x1 = (lb.pad_x + lb.width * lb.scale) * down
    y1 = (lb.pad_y + lb.height * lb.scale) * down
    # affine map prototype grid -> image pixels, so cv2.warpAffine samples only what the image needs
    sx, sy = (x1 - x0) / lb.width, (y1 - y0) / lb.height
    M = np.array([[sx, 0, x0 + 0.5 * sx - 0.5], [0, sy, y0 + 0.5 * sy - 0.5]], dtype=np.float64)
    boxes = _boxes_to_image(xyxy_input, lb)
    rois: list[tuple[int, int, int, int, F32] | None] = []
    for i in range(n):
        bx0, by0, bx1, by1 = boxes[i]
        c0, r0 = int(np.floor(bx0)), int(np.floor(by0))
        c1, r1 = int(np.ceil(bx1)), int(np.ceil(by1))
        c0, r0, c1, r1 = max(c0, 0), max(r0, 0), min(c1, lb.width), min(r1, lb.height)
        if c1 <= c0 or r1 <= r0:
            rois.append(None)
            continue
        Mi = M.copy()
        Mi[:, 2] += Mi[:, :2] @ np.array([c0, r0], dtype=np.float64)
        roi = cv2.warpAffine(
            logits[i], Mi, (c1 - c0, r1 - r0), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_REPLICATE,
        )
        # pixel centres inside the (fractional) box
        cols = np.arange(c0, c1) + 0.5
        rows = np.arange(r0, r1) + 0.5
        inside = ((rows >= by0) & (rows < by1))[:, None] & ((cols >= bx0) & (cols < bx1))[None, :]
        out[i, r0:r1, c0:c1] = (roi > 0) & inside
        # outside the box a logit never wins a pixel
        rois.append((c0, r0, c1, r1, np.where(inside, roi, -np.inf).astype(np.float32)))
    if class_ids is not None:
        _exclusive(out, rois, np.asarray(class_ids))
    return out


def _exclusive(masks: NDArray[np.bool_], rois: Sequence[tuple[int, int, int, int, F32] | None],
               class_ids: NDArray[np.intp]) -> None:
    """In place: where two same-class boxes overlap, a pixel stays only in the mask with the higher logit there
    (the lower index on a tie). Judged on the logits before any pixel is taken away, so order does not matter."""
    keep = masks.copy()
    for i, a in enumerate(rois):
        if a is None or class_ids[i] < 0:  # a negative id competes with none
            continue
        for j in range(i + 1, len(rois)):
            b = rois[j]
            if b is None or class_ids[j] != class_ids[i]:
                continue
            c0, r0 = max(a[0], b[0]), max(a[1], b[1])
            c1, r1 = min(a[2], b[2]), min(a[3], b[3])
            if c1 <= c0 or r1 <= r0:
                continue
            la = a[4][r0 - a[1]:r1 - a[1], c0 - a[0]:c1 - a[0]]
            lb_ = b[4][r0 - b[1]:r1 - b[1], c0 - b[0]:c1 - b[0]]
            keep[i, r0:r1, c0:c1] &= la >= lb_
            keep[j, r0:r1, c0:c1] &= lb_ > la
    masks &= keep


def _boxes_to_image(xyxy_input: F32, lb: Letterbox) -> F32:
    """Model-input boxes to original-image pixels, clipped to the image."""
    b = xyxy_input.astype(np.float32, copy=True)
    b[:, [0, 2]] = (b[:, [0, 2]] - lb.pad_x) / lb.scale
    b[:, [1, 3]] = (b[:, [1, 3]] - lb.pad_y) / lb.scale
    b[:, [0, 2]] = np.clip(b[:, [0, 2]], 0, lb.width)
    b[:, [1, 3]] = np.clip(b[:, [1, 3]], 0, lb.height)
    return b


@dataclass(frozen=True)
class RawDetections:
    """Decoded, NMS-filtered instances in model-input pixels, before masks are made."""

    xyxy: F32  # (n, 4) model-input pixels
    scores: F32  # (n,)
    class_ids: NDArray[np.intp]  # (n,)
    coefficients: F32  # (n, nm)

    def __len__(self) -> int:
        return len(self.scores)

    def __getitem__(self, index: NDArray[np.intp] | NDArray[np.bool_]) -> RawDetections:
        return RawDetections(self.xyxy[index], self.scores[index], self.class_ids[index], self.coefficients[index])


def decode(
    output0: F32,
    nc: int,
    conf: float | Sequence[float] | NDArray[np.float32] = 0.25,
    iou: float = 0.7,
    max_det: int = 100,
    max_candidates: int = 3000,
) -> RawDetections:
    """YOLOv8-seg head output ``(1, 4 + nc + nm, A)`` to instances: best class per anchor, score >= ``conf``
    (one threshold, or one per class id), class-aware NMS at ``iou``, at most ``max_det`` (best first)."""
    if output0.ndim != 3 or output0.shape[0] != 1 or output0.shape[1] < 4 + nc:
        raise InputError(f"output0: expected (1, 4 + {nc} + nm, anchors), got {output0.shape}")
    pred = output0[0].T  # (A, 4 + nc + nm)
    cls_scores = pred[:, 4 : 4 + nc]
    class_ids = np.argmax(cls_scores, axis=1)
    scores = cls_scores[np.arange(len(pred)), class_ids]
    thr = np.asarray(conf, dtype=np.float32)
    if thr.ndim == 1:
        if thr.shape != (nc,):
            raise InputError(f"conf: expected one threshold or {nc} (one per class), got {thr.shape[0]}")
        thr = thr[class_ids]
    cand = np.flatnonzero(scores >= thr)
    if len(cand) > max_candidates:
        cand = cand[np.argsort(-scores[cand], kind="stable")[:max_candidates]]
    xyxy = xywh_to_xyxy(pred[cand, :4].astype(np.float32))
    keep = nms_class_aware(xyxy, scores[cand].astype(np.float32), class_ids[cand], iou)[:max_det]
    return RawDetections(
        xyxy=xyxy[keep],
        scores=scores[cand][keep].astype(np.float32),
        class_ids=class_ids[cand][keep].astype(np.intp),
        coefficients=pred[cand][keep, 4 + nc :].astype(np.float32),
    )


@dataclass(frozen=True)
class ModelInfo:
    """What the model file says about itself."""

    path: str
    class_names: tuple[str, ...]  # semmap class per model class id
    input_size: int  # square input side, pixels
    num_masks: int
    metadata: Mapping[str, str]


def _metadata_classes(meta: Mapping[str, str]) -> list[str]:
    if "semmap_classes" in meta:
        names = json.loads(meta["semmap_classes"])
        if not isinstance(names, list):
            raise ValueError("semmap_classes is not a JSON list")
        return [str(n) for n in names]
    if "names" in meta:
        parsed = ast.literal_eval(meta["names"])
        if isinstance(parsed, dict):
            return [str(parsed[k]) for k in sorted(parsed)]
        if isinstance(parsed, list | tuple):
            return [str(n) for n in parsed]
    raise ValueError("no class names (metadata key 'semmap_classes' or 'names')")


def _metadata_imgsz(meta: Mapping[str, str], input_shape: Sequence[Any]) -> int:
    raw: Any = None
    if "semmap_imgsz" in meta:
        raw = json.loads(meta["semmap_imgsz"])
    elif "imgsz" in meta:
        raw = ast.literal_eval(meta["imgsz"])
    sizes = [int(v) for v in (raw if isinstance(raw, list | tuple) else [raw])] if raw is not None else []
    shape_hw = [d for d in input_shape[2:4] if isinstance(d, int)]
    if not sizes:
        sizes = shape_hw
    if len(set(sizes)) != 1:
        raise ValueError(f"expected a square input size, got {sizes or list(input_shape)}")
    if shape_hw and shape_hw != [sizes[0], sizes[0]]:
        raise ValueError(f"metadata imgsz {sizes[0]} disagrees with the input shape {list(input_shape)}")
    return sizes[0]


DEFAULT_CONF = 0.25
"""Score threshold of a model without a tuned ``semmap_conf`` in its metadata (ultralytics' default)."""
EXCLUSIVE_MIN_SCORE = 0.25
"""Detections from this score up share their class's pixels out (``OnnxDetector(exclusive_masks=True)``)."""
EXCLUSIVE_CLASSES = ("rubbish_bin",)
"""The classes whose masks are exclusive: bins, which stand side by side in pairs. Doors and benches are long and
detected in pieces (a jamb, half a bench) beside a detection of the whole: shared out, the whole would lose its
middle to the pieces (simulated buildings 6-15: exclusive masks for every class lost two benches). For
extinguishers, hydrants and evacuation boxes it changed no landmark on 6-15 but cost mask AP50 on the validation
frames (FP32: 0.675 -> 0.624, 0.723 -> 0.644, 0.671 -> 0.668; bins 0.640 either way)."""


def _tuned_thresholds(text: str, class_names: Sequence[str], p: Path) -> tuple[float, dict[str, float]]:
    """``semmap_conf`` metadata: a score for every class, or a JSON object ``{"class": score, ...}``
    (classes it leaves out keep ``default``, itself optional)."""
    try:
        value = json.loads(text)
    except ValueError:
        value = None
    items: dict[str, object] = value if isinstance(value, dict) else {"default": value}
    out: dict[str, float] = {}
    for k, v in items.items():
        if k != "default" and k not in class_names:
            raise ModelError(f"detector model {str(p)!r}: bad metadata: semmap_conf names {k!r}, not one of the "
                             f"model's classes {list(class_names)}")
        if isinstance(v, bool) or not isinstance(v, int | float) or not 0.0 <= v <= 1.0:
            raise ModelError(f"detector model {str(p)!r}: bad metadata: semmap_conf {text!r} is not a score in "
                             "[0, 1] or an object of class scores")
        out[k] = float(v)
    default = out.pop("default", DEFAULT_CONF)
    return default, out


def _tuned_confirm(text: str, class_names: Sequence[str], p: Path) -> dict[str, tuple[int, int]]:
    """``semmap_confirm`` metadata: ``{"class": "N/M", ...}``, the registrar rule tuned for this detector's
    classes (the others keep the registrar's defaults)."""
    try:
        value = json.loads(text)
    except ValueError:
        value = None
    if not isinstance(value, dict):
        raise ModelError(f"detector model {str(p)!r}: bad metadata: semmap_confirm {text!r} is not an object of "
                         'class rules such as {"door": "5/8"}')
    out: dict[str, tuple[int, int]] = {}
    for k, v in value.items():
        if k not in class_names:
            raise ModelError(f"detector model {str(p)!r}: bad metadata: semmap_confirm names {k!r}, not one of the "
                             f"model's classes {list(class_names)}")
        try:
            out[k] = parse_confirm_rule(v if isinstance(v, str) else repr(v))
        except ValueError as e:
            raise ModelError(f"detector model {str(p)!r}: bad metadata: semmap_confirm {k}: {e}") from None
    return out


class OnnxDetector:
    """YOLOv8-seg ONNX model on onnxruntime. Call it with an RGB uint8 image (H, W, 3).

    ``threads`` is onnxruntime's intra-op thread count (1 keeps one core free for mapping); ``spin`` lets
    its worker threads busy-wait for work instead of sleeping while a frame is being detected, and stop as
    soon as it is done (``session.force_spinning_stop``): faster with ``threads`` > 1, measured 10.7 vs
    15.3 ms for MS-YOLO INT8 at 320 on 2 cores, and no CPU burnt between frames; ``conf`` is
    the minimum class score (None: the model's tuned ``semmap_conf`` metadata, else 0.25), ``iou`` the
    same-class NMS overlap, ``max_det`` the most instances kept; ``rules=False`` ignores the model's tuned
    registrar rules (``semmap_confirm``, see ``class_confirm``); ``exclusive_masks=False`` lets masks of one
    class overlap, as ultralytics' do (see :func:`masks_from_prototypes`).
    Raises :class:`engine.errors.ModelError` for a missing, corrupt or wrongly shaped model.
    """

    def __init__(
        self,
        path: str | Path,
        threads: int = 1,
        conf: float | None = None,
        iou: float = 0.7,
        max_det: int = 100,
        spin: bool = False,
        rules: bool = True,
        exclusive_masks: bool = True,
        slicing: Slicing | None = None,
    ) -> None:
        if threads < 1:
            raise InputError(f"threads must be >= 1, got {threads}")
        if (conf is not None and not 0.0 <= conf <= 1.0) or not 0.0 <= iou <= 1.0:
            raise InputError(f"conf and iou must be in [0, 1], got conf={conf}, iou={iou}")
        self.iou, self.max_det = iou, max_det
        self.slicing = slicing
        """Also detect in tiles of the frame (:mod:`engine.detect.slicing`): ``slicing.passes`` runs per frame."""
        self.exclusive_masks = exclusive_masks
        """Same-class masks of the ``EXCLUSIVE_CLASSES`` share no pixel (see :func:`masks_from_prototypes`); False:
        ultralytics' masks."""
        p = Path(path)
        if not p.is_file():
            raise ModelError(f"detector model: expected an .onnx file, {str(p)!r} does not exist")
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3
        # Busy-waiting is off by default: on a 2-core robot computer the spinning pool steals the core that
        # mapping (and any other session) needs. Without it a second thread buys almost nothing for the INT8
        # model (each of its ~100 small ops pays a thread wake-up), so the service runs one thread. With it,
        # the pool stops spinning the moment a run returns (onnxruntime's own default spins on after a run):
        # same latency within a run, none of the idle busy-wait that slowed other sessions between frames.
        so.add_session_config_entry("session.intra_op.allow_spinning", "1" if spin else "0")
        if spin:
            so.add_session_config_entry("session.force_spinning_stop", "1")
        try:
            self.session = ort.InferenceSession(str(p), sess_options=so, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own Fail/InvalidProtobuf/... types
            raise ModelError(f"detector model {str(p)!r} is not a loadable ONNX model: {e}") from e
        self.info = self._read_info(p)
        if saturation_risk(self.info.metadata) and str(p.resolve()) not in _WARNED:
            _WARNED.add(str(p.resolve()))  # once per file and process (an eval loads the model once per building)
            logging.getLogger("semmap.detector").warning(
                "%s is INT8 with full 8-bit weights and this CPU has no VNNI: onnxruntime's u8s8 convolutions "
                "saturate here and detections will be worse than the model's; quantise it again with 7-bit weights "
                "(semmap model export --from-onnx FP32.onnx --data DATASET --out OUT)", p)
        self.input_name = self.session.get_inputs()[0].name
        self.exclusive_classes: tuple[str, ...] = (
            tuple(c for c in self.class_names if c in EXCLUSIVE_CLASSES) if exclusive_masks else ()
        )
        """The model's classes whose masks are exclusive (none when ``exclusive_masks`` is False)."""
        self._exclusive_ids = np.array([c in self.exclusive_classes for c in self.class_names], dtype=bool)
        self.conf: float = DEFAULT_CONF if conf is None else conf
        """Score threshold of classes without their own in ``class_conf``."""
        self.class_conf: dict[str, float] = {}
        """Per-class thresholds (from the model's tuned metadata), which override ``conf``."""
        if conf is None and "semmap_conf" in self.info.metadata:
            self.conf, self.class_conf = _tuned_thresholds(self.info.metadata["semmap_conf"], self.class_names, p)
        self.class_confirm: dict[str, tuple[int, int]] = {}
        """The registrar's (N, M) confirmation rule tuned for this detector, per class (``semmap_confirm``
        metadata; written by ``semmap model set-confirm``). The detector does not apply it: whoever maps its
        detections does (the service and ``semmap eval``), unless told another rule."""
        if rules and "semmap_confirm" in self.info.metadata:
            self.class_confirm = _tuned_confirm(self.info.metadata["semmap_confirm"], self.class_names, p)

    def threshold(self, class_name: str) -> float:
        return self.class_conf.get(class_name, self.conf)

    def passes(self, det: Detections) -> NDArray[np.bool_]:
        """(n,) which detections pass their class's threshold (float32 on both sides, as in decode)."""
        need = np.asarray([self.threshold(c) for c in det.class_names], dtype=np.float32)
        return np.asarray(det.scores >= need, dtype=bool)

    def keep(self, det: Detections) -> Detections:
        """The detections that pass their class's threshold (the detector's own filter, for cached output)."""
        ok = np.flatnonzero(self.passes(det))
        return det if len(ok) == len(det) else det[ok]

    def _read_info(self, p: Path) -> ModelInfo:
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        if len(inputs) != 1 or len(outputs) != 2:
            raise ModelError(
                f"detector model {str(p)!r}: expected a YOLOv8-seg export (1 input, 2 outputs: detections and "
                f"mask prototypes), got {len(inputs)} inputs and {len(outputs)} outputs"
            )
        meta = dict(self.session.get_modelmeta().custom_metadata_map)
        try:
            raw_names = _metadata_classes(meta)
            names = tuple(canonical_class(n) for n in raw_names)
            size = _metadata_imgsz(meta, inputs[0].shape)
        except (ValueError, SyntaxError, InputError) as e:
            raise ModelError(f"detector model {str(p)!r}: bad metadata: {e}") from e
        s0, s1 = outputs[0].shape, outputs[1].shape
        nm = s1[1] if len(s1) == 4 and isinstance(s1[1], int) else None
        if nm is None or len(s0) != 3 or (isinstance(s0[1], int) and s0[1] != 4 + len(names) + nm):
            raise ModelError(
                f"detector model {str(p)!r}: outputs {s0} and {s1} do not fit {len(names)} classes "
                "(expected (1, 4 + classes + masks, anchors) and (1, masks, H/4, W/4))"
            )
        return ModelInfo(str(p), names, size, int(nm), meta)

    @property
    def class_names(self) -> tuple[str, ...]:
        return self.info.class_names

    @property
    def input_size(self) -> int:
        return self.info.input_size

    def preprocess(self, image: NDArray[np.uint8]) -> tuple[F32, Letterbox]:
        """RGB uint8 (H, W, 3) to the model's float32 (1, 3, S, S) input and the letterbox used."""
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise InputError(f"image: expected RGB uint8 (H, W, 3), got {image.dtype} {image.shape}")
        boxed, lb = letterbox(image, self.input_size)
        x = np.ascontiguousarray(boxed.transpose(2, 0, 1)[None], dtype=np.float32) / np.float32(255.0)
        return x, lb

    def run(self, x: F32) -> tuple[F32, F32]:
        """Raw model outputs for a preprocessed input."""
        out0, out1 = self.session.run(None, {self.input_name: x})
        return np.asarray(out0, np.float32), np.asarray(out1, np.float32)

    def __call__(self, image: NDArray[np.uint8]) -> Detections:
        thr = [self.threshold(c) for c in self.class_names] if self.class_conf else self.conf
        return self._detect(image, thr)

    def detect_split(self, image: NDArray[np.uint8], floor: float) -> tuple[Detections, Detections]:
        """(detections at the class thresholds, the others from ``floor`` up): the first is exactly what
        ``self(image)`` returns (class-aware NMS keeps a class's higher scores whatever lower ones it is given);
        the second is the registrar's weak evidence (``Registrar.step(weak=...)``)."""
        det = self._detect(image, [min(self.threshold(c), floor) for c in self.class_names])
        strong = self.passes(det)
        return det[np.flatnonzero(strong)], det[np.flatnonzero(~strong)]

    def _detect(self, image: NDArray[np.uint8], thr: float | list[float]) -> Detections:
        full = self._detect_once(image, thr)
        if self.slicing is None:
            return full
        tiles = [((x, y, w, h), self._detect_once(np.ascontiguousarray(image[y:y + h, x:x + w]), thr))
                 for x, y, w, h in self.slicing.windows(*image.shape[:2])]
        return self.slicing.merge(full, tiles, self.max_det)

    def _detect_once(self, image: NDArray[np.uint8], thr: float | list[float]) -> Detections:
        x, lb = self.preprocess(image)
        out0, protos = self.run(x)
        nc = len(self.class_names)
        need = np.broadcast_to(np.asarray(thr, dtype=np.float32), (nc,))
        # Exclusive masks are shared out among every detection from EXCLUSIVE_MIN_SCORE up, whatever this call's
        # thresholds: a mask is then the same in every call (the service's, an eval's cached at a lower score).
        exclusive = self._exclusive_ids
        floor = np.where(exclusive, np.minimum(need, np.float32(EXCLUSIVE_MIN_SCORE)), need)
        raw = decode(out0, nc, floor, self.iou, self.max_det)
        wanted = raw.scores >= need[raw.class_ids]
        if not wanted.all():
            # those below the thresholds only matter where a wanted one of their class overlaps them
            overlap = box_iou_batch(raw.xyxy, raw.xyxy[wanted]) > 0
            same = raw.class_ids[:, None] == raw.class_ids[wanted][None, :]
            raw = raw[wanted | (overlap & same).any(axis=1)]
            wanted = raw.scores >= need[raw.class_ids]
        if not wanted.any():
            return Detections.empty(lb.height, lb.width)
        compete = None
        if exclusive.any():  # a detection below the floor, or of another class, competes with none (an id of its own)
            ok = exclusive[raw.class_ids] & (raw.scores >= np.float32(EXCLUSIVE_MIN_SCORE))
            compete = np.where(ok, raw.class_ids, -1 - np.arange(len(raw)))
        masks = masks_from_prototypes(raw.coefficients, protos[0], raw.xyxy, lb, self.input_size, compete)
        if not wanted.all():
            keep = np.flatnonzero(wanted)
            raw, masks = raw[keep], masks[keep]
        return Detections(
            tuple(self.class_names[i] for i in raw.class_ids),
            np.clip(raw.scores, 0.0, 1.0).astype(np.float32),
            _boxes_to_image(raw.xyxy, lb),
            masks,
        )


# The shipped models, relative to a source checkout (``models/weights/``); SEMMAP_DETECTOR_MODEL overrides them.
DEFAULT_MODEL = Path(__file__).resolve().parents[2] / "models" / "weights" / "msyolo-320-int8.onnx"
DEFAULT_MODEL_FP32 = DEFAULT_MODEL.with_name("msyolo-320.onnx")


def default_model(cpuinfo: str | None = None) -> Path:
    """The shipped MS-YOLO this CPU runs fastest: INT8 where it has VNNI (measured: 12.1 ms against FP32's
    16.7), FP32 on an x86 CPU without it, where onnxruntime's INT8 convolutions are slower than FP32 (measured on
    an AVX2 CPU: 38.7 against 32.9 ms with 2 threads, 65.1 against 57.8 with 1). INT8 where that cannot be told
    (not x86 Linux). Both files carry the same tuned thresholds and rules. ``cpuinfo``: ``/proc/cpuinfo`` text
    (default: this machine's)."""
    return DEFAULT_MODEL_FP32 if cpu_has_vnni(cpuinfo) is False else DEFAULT_MODEL


def resolve_model_path(spec: str) -> Path:
    """``"model"`` -> ``$SEMMAP_DETECTOR_MODEL``, else the shipped MS-YOLO for this CPU (:func:`default_model`);
    otherwise ``spec`` as a path.

    Raises :class:`engine.errors.InputError` for a spec that names no .onnx file and
    :class:`engine.errors.ModelError` when the file is not there.
    """
    if spec == "model":
        p = Path(os.environ.get("SEMMAP_DETECTOR_MODEL") or default_model())
    else:
        p = Path(spec)
        if p.suffix != ".onnx":
            raise InputError(f"detector: expected 'oracle', 'model' or a path to an .onnx file, got {spec!r}")
    if not p.is_file():
        raise ModelError(f"detector model {str(p)!r} does not exist (expected an .onnx file from semmap model export)")
    return p


_VNNI_FLAGS = {"avx512_vnni", "avx_vnni", "amx_int8"}
_WARNED: set[str] = set()


def cpu_has_vnni(cpuinfo: str | None = None) -> bool | None:
    """Whether this x86 CPU has an 8-bit dot-product instruction (AVX512-VNNI, AVX-VNNI or AMX): from
    ``cpuinfo`` text (default: ``/proc/cpuinfo``). None where that cannot be told (not Linux, not x86)."""
    if cpuinfo is None:
        return _host_vnni()
    cores = [set(v.split()) for k, sep, v in (line.partition(":") for line in cpuinfo.splitlines())
             if sep and k.strip() == "flags"]  # fmt: skip
    if not cores:
        return None
    return all(_VNNI_FLAGS & flags for flags in cores)  # every core (they normally list the same flags)


@functools.cache
def _host_vnni() -> bool | None:
    """:func:`cpu_has_vnni` of this machine, read once."""
    if platform.system() != "Linux" or platform.machine().lower() not in ("x86_64", "amd64"):
        return None
    try:
        return cpu_has_vnni(Path("/proc/cpuinfo").read_text(errors="replace"))
    except OSError:
        return None


def saturation_risk(metadata: Mapping[str, str], cpuinfo: str | None = None) -> bool:
    """True for an INT8 model with full 8-bit weights on an x86 CPU without VNNI: onnxruntime's u8s8
    convolution adds byte-pair products in 16-bit lanes there and saturates (``models/export.py``; measured:
    mask mAP50 0.591 instead of 0.696). Files exported with 7-bit weights (``semmap_weight_bits`` 7) are safe."""
    if not metadata.get("semmap_precision", "").startswith("int8"):
        return False
    if metadata.get("semmap_weight_bits") == "7":
        return False
    return cpu_has_vnni(cpuinfo) is False


def load_detector(
    path: str | Path, threads: int = 1, conf: float | None = None, spin: bool = False, exclusive_masks: bool = True,
    slicing: Slicing | None = None,
) -> OnnxDetector:
    """The detector the service and ``semmap eval --detector model|PATH.onnx`` run."""
    return OnnxDetector(
        resolve_model_path(str(path)), threads=threads, conf=conf, spin=spin, exclusive_masks=exclusive_masks,
        slicing=slicing,
    )
