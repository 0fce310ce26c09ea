"""Detector quality on a dataset's validation split: precision, recall, mAP50, mAP50-95, boxes and masks, per class.

    PYTHONPATH=. .venv-train/bin/python -m models.evaluate --weights W.onnx|W.pt [W2 ...] --data out/dataset [--json P]

Runs ultralytics' segmentation validator (the same metric code the trainer reports; an ONNX file runs on
onnxruntime through ultralytics' backend) at the model's input size, conf 0.001, IoU 0.7, as ultralytics
validates. Several weights are evaluated on the same images and printed side by side.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any


def evaluate(weights: Path, data: Path, imgsz: int, split: str = "val") -> dict[str, Any]:
    from ultralytics import YOLO

    import models.msyolo  # noqa: F401  (checkpoints pickle models.msyolo.MSYOLOSeg)

    model = YOLO(str(weights), task="segment")
    m = model.val(data=str(data), imgsz=imgsz, batch=1 if weights.suffix == ".onnx" else 16, split=split,
                  device="cpu", plots=False, verbose=False, workers=0)
    names = m.names
    out: dict[str, Any] = {"weights": str(weights), "imgsz": imgsz, "split": split}
    for key, part in (("box", m.box), ("mask", m.seg)):
        out[key] = {"precision": float(part.mp), "recall": float(part.mr), "mAP50": float(part.map50),
                    "mAP50-95": float(part.map)}
        per = {}
        for j, c in enumerate(m.ap_class_index):
            per[str(names[int(c)])] = {"precision": float(part.p[j]), "recall": float(part.r[j]),
                                      "mAP50": float(part.ap50[j]), "mAP50-95": float(part.ap[j])}
        out[key]["per_class"] = per
    out["speed_ms_per_image"] = {k: float(v) for k, v in m.speed.items()}
    return out


def _table(results: list[dict[str, Any]]) -> str:
    lines = []
    head = f"{'weights':<34} {'part':<5} {'class':<18} {'P':>6} {'R':>6} {'mAP50':>6} {'50-95':>6}"
    lines.append(head)
    for r in results:
        name = Path(r["weights"]).name
        for part in ("box", "mask"):
            s = r[part]
            lines.append(f"{name:<34} {part:<5} {'all':<18} {s['precision']:6.3f} {s['recall']:6.3f} "
                         f"{s['mAP50']:6.3f} {s['mAP50-95']:6.3f}")
            for c, v in s["per_class"].items():
                lines.append(f"{'':<34} {part:<5} {c:<18} {v['precision']:6.3f} {v['recall']:6.3f} "
                             f"{v['mAP50']:6.3f} {v['mAP50-95']:6.3f}")
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--weights", nargs="+", required=True, help="one or more .pt or .onnx files")
    p.add_argument("--data", required=True, help="dataset folder holding data.yaml")
    p.add_argument("--imgsz", type=int, default=320)
    p.add_argument("--split", default="val")
    p.add_argument("--json", dest="json_path", nargs="?", const="-", default=None, metavar="PATH",
                   help="JSON: printed after the table, or written to PATH")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="semmap model eval", description=__doc__.split("\n")[0])
    add_arguments(p)
    a = p.parse_args(argv)
    data = Path(a.data)
    data_yaml = data / "data.yaml" if data.is_dir() else data
    if not data_yaml.is_file():
        raise SystemExit(f"semmap: error: no data.yaml at {data_yaml}")
    results = []
    for w in a.weights:
        wp = Path(w)
        if not wp.is_file():
            raise SystemExit(f"semmap: error: weights {w!r} do not exist")
        results.append(evaluate(wp, data_yaml, a.imgsz, a.split))
    print(_table(results))
    payload = json.dumps(results if len(results) > 1 else results[0], indent=2) + "\n"
    if a.json_path == "-":
        print(payload, end="")
    elif a.json_path:
        Path(a.json_path).write_text(payload)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
