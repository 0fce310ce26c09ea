"""The detector stage: an ONNX instance-segmentation model turns a colour image into Detections.

- :class:`OnnxDetector` (``onnx_detector``): onnxruntime only (no torch); letterbox, decode, class-aware
  NMS, prototype masks at the frame's resolution; class names and input size from the model's metadata.
- :class:`Slicing` (``slicing``): detect in the whole frame and in overlapping tiles, for small objects.
- ``dataset``: check a YOLO-seg training set, convert Labelme polygons (the paper's annotations) to it,
  pack a shrunk copy to train on another machine.
- ``bench``: latency medians of ONNX models on this CPU.
- ``metadata``: write tuned thresholds and confirmation rules into a model file's metadata.

Training, export and the architecture live in ``models/`` (torch + ultralytics, the ``train`` extra).
"""

from engine.detect.dataset import (
    DatasetReport,
    convert_labelme_folder,
    labelme_to_yolo,
    pack_dataset,
    validate_dataset,
)
from engine.detect.onnx_detector import ModelInfo, OnnxDetector, load_detector
from engine.detect.slicing import Slicing

__all__ = [
    "DatasetReport",
    "ModelInfo",
    "OnnxDetector",
    "Slicing",
    "convert_labelme_folder",
    "labelme_to_yolo",
    "load_detector",
    "pack_dataset",
    "validate_dataset",
]
