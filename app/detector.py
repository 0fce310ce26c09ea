"""The server-side detector: the MS-YOLO ONNX model on onnxruntime (engine.detect), fed BGR frames."""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from engine.detections import Detections


def load(
    path: str | Path, threads: int = 1, conf: float | None = None, spin: bool = False
) -> Callable[[NDArray[np.uint8]], Detections]:
    """A callable BGR image -> Detections (frames are decoded by OpenCV, the model wants RGB)."""
    from engine.detect.onnx_detector import load_detector

    model = load_detector(path, threads=threads, conf=conf, spin=spin)  # "model" = the shipped MS-YOLO INT8
    per = "".join(f", {c} {v:g}" for c, v in model.class_conf.items())
    logging.getLogger("semmap.detector").info(
        "server-side detector %s: %d classes at %d px, %d thread(s)%s, score threshold %g%s",
        model.info.path, len(model.class_names), model.input_size, threads, " spinning" if spin else "",
        model.conf, per,
    )

    def detect(bgr: NDArray[np.uint8]) -> Detections:
        return model(np.ascontiguousarray(bgr[..., ::-1]))

    return detect
