"""Check the engine's ONNX detector against ultralytics' predictor on one image (training venv).

    PYTHONPATH=. .venv-train/bin/python -m models.parity models/weights/msyolo-320.onnx models/weights/sample-val.jpg

Prints both detection counts and, instance by instance (both sorted by score), class, score, largest box
corner difference in pixels and mask IoU (ultralytics' ``retina_masks`` upsampling vs the engine's).
"""

from __future__ import annotations

import sys

import cv2
import numpy as np


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2:
        raise SystemExit("usage: python -m models.parity MODEL.onnx IMAGE")
    from ultralytics import YOLO

    from engine.detect.onnx_detector import OnnxDetector

    model, image = args
    bgr = cv2.imread(image)
    det = OnnxDetector(model, threads=2, conf=0.25, iou=0.7, exclusive_masks=False)  # ultralytics lets masks overlap
    r = YOLO(model, task="segment").predict(bgr, imgsz=det.input_size, conf=0.25, iou=0.7, verbose=False,
                                            retina_masks=True)[0]
    ub, uc, us = r.boxes.xyxy.numpy(), r.boxes.cls.numpy().astype(int), r.boxes.conf.numpy()
    um = r.masks.data.numpy() > 0.5 if r.masks is not None else np.zeros((0, *bgr.shape[:2]), bool)
    o = det(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    print(f"ultralytics {len(ub)} detections, engine {len(o)}")
    for i in range(min(len(ub), len(o))):
        iou = (um[i] & o.masks[i]).sum() / max((um[i] | o.masks[i]).sum(), 1)
        print(f"{det.class_names[uc[i]]:>18} / {o.class_names[i]:<18} score {us[i]:.3f} / {o.scores[i]:.3f}  "
              f"box diff {np.abs(ub[i] - o.xyxy[i]).max():.2f} px  mask IoU {iou:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
