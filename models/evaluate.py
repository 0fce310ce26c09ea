"""Detector quality on a dataset's validation split: precision, recall, mAP50, mAP50-95, boxes and masks, per class.

    PYTHONPATH=. .venv-train/bin/python -m models.evaluate --weights W.onnx|W.pt [W2 ...] --data out/dataset [--json P]

Runs ultralytics' segmentation validator (the same metric code the trainer reports; an ONNX file runs on
onnxruntime through ultralytics' backend) at the model's input size, conf 0.001, IoU 0.7, as ultralytics
validates. Several weights are evaluated on the same images and printed side by side.

``--by-size`` adds mask AP50 per object size, COCO-style (small < 32^2, medium 32^2-96^2, large > 96^2 pixels
of the label's area in the dataset's image; in a range, ground truth of other sizes and detections matched to
it are ignored, 101-point interpolation). It runs the ONNX file through semmap's own detector
(``engine.detect.OnnxDetector``: the service's letterbox, decode, NMS and masks at conf 0.01), so it also
checks that the deployed path scores what ultralytics' validator does. ``--slices 2x0.6`` scores the same detector
run sliced too (``engine.detect.slicing``: the frame whole and in tiles, for small objects), side by side;
``--by-size-only`` skips ultralytics' validator.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from engine.detect.slicing import Slicing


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


SIZE_RANGES = {"all": (0.0, float("inf")), "small": (0.0, 32.0**2), "medium": (32.0**2, 96.0**2),
               "large": (96.0**2, float("inf"))}


def _ap101(tp: Any, scores: Any, n_gt: int) -> float:
    import numpy as np

    if n_gt == 0:
        return float("nan")
    if len(scores) == 0:
        return 0.0
    order = np.argsort(-np.asarray(scores), kind="stable")
    hits = np.asarray(tp, dtype=np.float64)[order]
    ctp, cfp = np.cumsum(hits), np.cumsum(1.0 - hits)
    recall = ctp / n_gt
    precision = ctp / np.maximum(ctp + cfp, 1e-12)
    precision = np.maximum.accumulate(precision[::-1])[::-1]  # the precision envelope
    idx = np.searchsorted(recall, np.linspace(0.0, 1.0, 101), side="left")
    return float(np.mean([precision[i] if i < len(precision) else 0.0 for i in idx]))


def match_in_range(ious: Any, gt_area: Any, pred_area: Any, scores: Any, lo: float, hi: float,
                   iou: float = 0.5) -> tuple[list[tuple[float, int]], int]:
    """One image, one class, one size range, as ``COCOeval.evaluateImg`` does it: detections (rows of ``ious``,
    any order) matched greedily by score to ground truth (columns) at IoU >= ``iou``, preferring ground truth
    in the range; ground truth outside ``lo <= area < hi`` is ignored, and so are detections matched to it or
    left unmatched with their own area outside the range. Returns ((score, 1 = TP / 0 = FP), ...) and the
    number of ground-truth objects in the range."""
    import numpy as np

    g_area = np.asarray(gt_area, dtype=np.float64).reshape(-1)
    ignore = ~((g_area >= lo) & (g_area < hi))
    order_gt = sorted(range(len(g_area)), key=lambda j: bool(ignore[j]))  # in-range ground truth first
    taken = np.zeros(len(g_area), bool)
    rows: list[tuple[float, int]] = []
    for k in sorted(range(len(scores)), key=lambda k: -float(scores[k])):
        best, best_iou = -1, iou
        for j in order_gt:
            if taken[j] or ious[k][j] < best_iou:
                continue
            if best >= 0 and not ignore[best] and ignore[j]:
                break
            best, best_iou = j, float(ious[k][j])
        if best >= 0:
            taken[best] = True
            if not ignore[best]:
                rows.append((float(scores[k]), 1))
        elif lo <= float(pred_area[k]) < hi:
            rows.append((float(scores[k]), 0))
    return rows, int((~ignore).sum())


def _label_dir(images_dir: Path) -> Path:
    """Ultralytics' rule (``engine.detect.dataset.labels_dir``), or a clear error."""
    from engine.detect.dataset import labels_dir

    found = labels_dir(images_dir)
    if found is None:
        raise SystemExit(f"semmap: error: {images_dir} has no 'images' folder in its path; cannot find labels")
    return found


def evaluate_by_size(weights: Path, data: Path, split: str = "val", conf: float = 0.01,
                     iou: float = 0.5, exclusive_masks: bool = True, slicing: Slicing | None = None) -> dict[str, Any]:
    """Mask AP at ``iou`` per class and size range (half-open: ``lo <= area < hi`` pixels), from semmap's
    detector on ``split``'s labelled images (``exclusive_masks`` and ``slicing``: as the detector's options)."""
    import cv2
    import numpy as np
    import yaml

    from engine.classes import canonical_class
    from engine.detect.dataset import dataset_names
    from engine.detect.onnx_detector import OnnxDetector
    from engine.errors import InputError

    if weights.suffix != ".onnx":
        raise SystemExit(f"semmap: error: --by-size needs an .onnx file, got {weights}")
    cfg = yaml.safe_load(data.read_text())
    root = Path(cfg.get("path") or ".")
    if not root.is_absolute():
        root = data.parent / root
    try:
        names = [canonical_class(n) for n in dataset_names(cfg, data)]
    except InputError as e:
        raise SystemExit(f"semmap: error: {e}") from None
    if not isinstance(cfg.get(split), str):
        raise SystemExit(f"semmap: error: data.yaml's {split!r} must be one folder, got {cfg.get(split)!r}")
    images_dir = root / cfg[split]
    labels_dir = _label_dir(images_dir)
    det = OnnxDetector(weights, conf=conf, threads=2, exclusive_masks=exclusive_masks, slicing=slicing)
    det.class_conf = {}
    if list(det.class_names) != names:
        raise SystemExit(f"semmap: error: the model's classes {list(det.class_names)} are not data.yaml's {names}")
    images = sorted(images_dir.glob("*.jpg"))
    if not images:
        raise SystemExit(f"semmap: error: no .jpg images under {images_dir}")
    if not any(labels_dir.glob("*.txt")):
        raise SystemExit(f"semmap: error: no label files under {labels_dir}")
    t0 = time.perf_counter()
    rec: dict[tuple[str, str], list[tuple[float, int]]] = {}  # (class, range) -> [(score, TP?)]
    n_gt: dict[tuple[str, str], int] = {}
    n_instances = 0
    for img_path in images:
        bgr = cv2.imread(str(img_path))
        if bgr is None:
            raise SystemExit(f"semmap: error: cannot read {img_path}")
        h, w = bgr.shape[:2]
        out = det(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        label = labels_dir / (img_path.stem + ".txt")
        gts: list[tuple[str, Any]] = []
        for line in (label.read_text().splitlines() if label.exists() else []):
            v = line.split()
            if not v:
                continue
            poly = (np.asarray(v[1:], dtype=np.float64).reshape(-1, 2) * [w, h]).round().astype(np.int32)
            m = np.zeros((h, w), np.uint8)
            cv2.fillPoly(m, [poly], 1)
            gts.append((names[int(v[0])], m.astype(bool)))
        n_instances += len(gts)
        for c in names:
            g = [m for n, m in gts if n == c]
            p = [i for i in range(len(out)) if out.class_names[i] == c]
            ious = [[(out.masks[i] & gm).sum() / max((out.masks[i] | gm).sum(), 1) for gm in g] for i in p]
            g_area = [float(gm.sum()) for gm in g]
            p_area = [float(out.masks[i].sum()) for i in p]
            scores = [float(out.scores[i]) for i in p]
            for rname, (lo, hi) in SIZE_RANGES.items():
                rows, n = match_in_range(ious, g_area, p_area, scores, lo, hi, iou)
                rec.setdefault((c, rname), []).extend(rows)
                n_gt[(c, rname)] = n_gt.get((c, rname), 0) + n
    result: dict[str, Any] = {"weights": str(weights), "split": split, "images": len(images),
                              "instances": n_instances, "conf": conf, "iou": iou,
                              "slicing": None if slicing is None else slicing.spec,
                              "seconds": round(time.perf_counter() - t0, 1), "mask_ap50": {}}
    for rname in SIZE_RANGES:
        per = {}
        for c in names:
            rows = rec.get((c, rname), [])
            ap = _ap101([t for _, t in rows], [s for s, _ in rows], n_gt.get((c, rname), 0))
            per[c] = {"ap50": None if ap != ap else ap, "instances": n_gt.get((c, rname), 0)}
        valid = [v["ap50"] for v in per.values() if v["ap50"] is not None]
        result["mask_ap50"][rname] = {"mAP50": float(np.mean(valid)) if valid else None,
                                      "instances": sum(v["instances"] for v in per.values()), "per_class": per}
    return result


NEGATIVES_TARGET = 0.1
"""False objects per image allowed on images without any of our classes, at the tuned thresholds."""


def evaluate_negatives(weights: Path, folder: Path, threads: int = 2) -> dict[str, Any]:
    """False objects per image on ``folder``'s images (``.jpg``, ``.jpeg``, ``.png``, searched recursively), which
    hold none of our classes: every detection at the model's tuned per-class thresholds is a false object."""
    import cv2

    from engine.detect.onnx_detector import OnnxDetector

    if weights.suffix != ".onnx":
        raise SystemExit(f"semmap: error: --negatives needs an .onnx file (semmap's own detector), got {weights}")
    if not folder.is_dir():
        raise SystemExit(f"semmap: error: --negatives: {folder} is not a folder")
    images = sorted(p for p in folder.rglob("*") if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    if not images:
        raise SystemExit(f"semmap: error: --negatives: no .jpg/.jpeg/.png images under {folder}")
    det = OnnxDetector(weights, threads=threads)
    per_class = {c: 0 for c in det.class_names}
    worst: list[tuple[int, str, list[tuple[str, float]]]] = []
    t0 = time.perf_counter()
    for img_path in images:
        bgr = cv2.imread(str(img_path))
        if bgr is None:
            raise SystemExit(f"semmap: error: cannot read {img_path}")
        out = det(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
        for name in out.class_names:
            per_class[name] += 1
        if len(out):
            found = [(n, round(float(s), 3)) for n, s in zip(out.class_names, out.scores, strict=True)]
            worst.append((len(out), str(img_path.relative_to(folder)), found))
    total = sum(per_class.values())
    worst.sort(key=lambda w: -w[0])
    return {
        "weights": str(weights),
        "negatives": str(folder),
        "images": len(images),
        "thresholds": {c: det.threshold(c) for c in det.class_names},
        "false_objects": total,
        "false_objects_per_image": total / len(images),
        "per_class_per_image": {c: n / len(images) for c, n in per_class.items()},
        "images_with_false_objects": len(worst),
        "worst": [{"image": name, "detections": found} for _n, name, found in worst[:10]],
        "target_per_image": NEGATIVES_TARGET,
        "meets_target": total / len(images) <= NEGATIVES_TARGET,
        "seconds": round(time.perf_counter() - t0, 1),
    }


def _negatives_table(results: list[dict[str, Any]]) -> str:
    lines = [f"false objects per image on images without our classes (tuned thresholds; target <= {NEGATIVES_TARGET})",
             f"{'weights':<34} {'images':>6} {'all':>7} " + " ".join(f"{c[:12]:>12}" for c in
                                                                      results[0]["per_class_per_image"])]  # fmt: skip
    for r in results:
        lines.append(f"{Path(r['weights']).name:<34} {r['images']:>6} {r['false_objects_per_image']:>7.3f} "
                     + " ".join(f"{v:>12.3f}" for v in r["per_class_per_image"].values()))
    return "\n".join(lines)


def _size_table(results: list[dict[str, Any]]) -> str:
    def label(r: dict[str, Any]) -> str:
        return Path(r["weights"]).name + (f" sliced {r['slicing']}" if r.get("slicing") else "")

    width = max([34, *(len(label(r)) + 1 for r in results)])
    lines = [f"mask AP50 by object size (semmap's detector, conf {results[0]['conf']}; small < 32^2 px, "
             f"large > 96^2 px in the dataset's images)",
             f"{'weights':<{width}} {'class':<18} " + " ".join(f"{r:>13}" for r in SIZE_RANGES)]
    for r in results:
        name = label(r)
        for c in ["all", *r["mask_ap50"]["all"]["per_class"]]:
            cells = []
            for k in SIZE_RANGES:
                part = r["mask_ap50"][k]
                ap = part["mAP50"] if c == "all" else part["per_class"][c]["ap50"]
                n = part["instances"] if c == "all" else part["per_class"][c]["instances"]
                cells.append(f"{'-' if ap is None else f'{ap:.3f}':>6} ({n:>4})")
            lines.append(f"{name if c == 'all' else '':<{width}} {c:<18} " + " ".join(cells))
    return "\n".join(lines)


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
    p.add_argument("--data", help="dataset folder holding data.yaml (needed unless --negatives is given)")
    p.add_argument("--negatives", metavar="DIR",
                   help="also (or only, without --data) count false objects per image on DIR's images, which hold "
                        "none of our classes, at the tuned thresholds; semmap's own detector (.onnx), no torch needed")
    p.add_argument("--imgsz", type=int, default=320)
    p.add_argument("--split", default="val")
    p.add_argument("--by-size", action="store_true",
                   help="also mask AP50 per object size (small/medium/large), from semmap's own detector (.onnx)")
    p.add_argument("--slices", nargs="+", default=[], metavar="GRIDxTILE",
                   help="with --by-size: also score the detector run sliced, once per setting (e.g. 2x0.6: the frame "
                        "whole and in 2x2 tiles of 0.6 of its side; see engine.detect.slicing)")
    p.add_argument("--by-size-only", action="store_true",
                   help="only semmap's by-size scores (--by-size), without ultralytics' validator: runs in the runtime "
                        "environment, no torch needed")
    p.add_argument("--json", dest="json_path", default=None, metavar="PATH",
                   help="write the scores as JSON to PATH (-: to stdout, the tables to stderr)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="semmap model eval", description=__doc__.split("\n")[0])
    add_arguments(p)
    a = p.parse_args(argv)
    if a.data is None and a.negatives is None:
        p.error("give --data DIR (a YOLO dataset), --negatives DIR (images without our classes), or both")
    for w in a.weights:
        if not Path(w).is_file():
            raise SystemExit(f"semmap: error: weights {w!r} do not exist")
    text = sys.stderr if a.json_path == "-" else sys.stdout  # --json -: the JSON alone on stdout
    negatives: list[dict[str, Any]] = []
    if a.negatives is not None:
        negatives = [evaluate_negatives(Path(w), Path(a.negatives)) for w in a.weights]
        print(_negatives_table(negatives), file=text)
        if a.data is None:
            _write(negatives if len(negatives) > 1 else negatives[0], a.json_path)
            return 0
    data = Path(a.data)
    data_yaml = data / "data.yaml" if data.is_dir() else data
    if not data_yaml.is_file():
        raise SystemExit(f"semmap: error: no data.yaml at {data_yaml}")
    from engine.detect.slicing import Slicing
    from engine.errors import InputError

    a.by_size = a.by_size or a.by_size_only or bool(a.slices)
    try:
        slicings = [Slicing.parse(s) for s in a.slices]
    except InputError as e:
        raise SystemExit(f"semmap: error: --slices: {e}") from None
    if a.by_size and any(Path(w).suffix != ".onnx" for w in a.weights):
        raise SystemExit("semmap: error: --by-size needs .onnx weights (it runs semmap's own detector)")
    results: list[dict[str, Any]] = []
    if not a.by_size_only:
        results = [evaluate(Path(w), data_yaml, a.imgsz, a.split) for w in a.weights]
        print(_table(results), file=text)
    if a.by_size:
        runs = [None, *[s for s in slicings if s is not None]]
        sized = [[evaluate_by_size(Path(w), data_yaml, a.split, slicing=s) for s in runs] for w in a.weights]
        print(file=text)
        print(_size_table([z for zs in sized for z in zs]), file=text)
        if a.by_size_only:
            results = [{"weights": w} for w in a.weights]
        for r, zs in zip(results, sized, strict=True):
            r["mask_ap50_by_size"] = zs[0]
            if len(zs) > 1:
                r["mask_ap50_by_size_sliced"] = zs[1:]
    for r, n in zip(results, negatives, strict=False):
        r["negatives"] = n
    _write(results if len(results) > 1 else results[0], a.json_path)
    return 0


def _write(result: Any, json_path: str | None) -> None:
    payload = json.dumps(result, indent=2) + "\n"
    if json_path == "-":
        print(payload, end="")
    elif json_path:
        Path(json_path).write_text(payload)


if __name__ == "__main__":
    raise SystemExit(main())
