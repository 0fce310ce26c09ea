"""The server-side detector: the MS-YOLO ONNX model on onnxruntime (engine.detect), fed BGR frames."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from engine.detections import Detections

if TYPE_CHECKING:
    from engine.detect.onnx_detector import OnnxDetector
    from engine.detect.slicing import Slicing


class ServerDetector:
    """Call it with a BGR image (frames are decoded by OpenCV, the model wants RGB) -> Detections."""

    def __init__(self, model: OnnxDetector) -> None:
        self.model = model

    @property
    def class_confirm(self) -> dict[str, tuple[int, int]]:
        """The registrar rules the model was tuned with (``semmap model set-confirm``)."""
        return self.model.class_confirm

    def __call__(self, bgr: NDArray[np.uint8]) -> Detections:
        return self.model(np.ascontiguousarray(bgr[..., ::-1]))

    def split(self, bgr: NDArray[np.uint8], floor: float) -> tuple[Detections, Detections | None]:
        """(detections at the model's thresholds, the weaker ones from ``floor`` up: the registrar's weak
        evidence; None when ``floor`` is 1 or more, i.e. none asked for)."""
        if floor >= 1:
            return self(bgr), None
        return self.model.detect_split(np.ascontiguousarray(bgr[..., ::-1]), floor)


def load(path: str | Path, threads: int = 1, conf: float | None = None, spin: bool = False,
         slicing: Slicing | None = None) -> ServerDetector:
    """The detector ``path`` names ("model" = the shipped MS-YOLO for this CPU, or an .onnx file), logged."""
    from engine.detect.onnx_detector import load_detector

    model = load_detector(path, threads=threads, conf=conf, spin=spin, slicing=slicing)
    per = "".join(f", {c} {v:g}" for c, v in model.class_conf.items())
    rules = "".join(f", {c} {n}/{m}" for c, (n, m) in model.class_confirm.items())
    logging.getLogger("semmap.detector").info(
        "server-side detector %s: %d classes at %d px%s, %d thread(s)%s, score threshold %g%s%s",
        model.info.path, len(model.class_names), model.input_size,
        f", sliced {slicing.spec} ({slicing.passes} passes per frame)" if slicing else "", threads,
        " spinning" if spin else "",
        model.conf, per, f"; tuned confirmation rules{rules}" if rules else "",
    )
    return ServerDetector(model)
