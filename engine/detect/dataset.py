"""Detector training data: check an Ultralytics YOLO-seg dataset, convert Labelme polygons to it.

Layout checked (what ``semmap sim dataset`` writes and ultralytics reads)::

    DIR/data.yaml                 path, train, val (folders of images), names {0: door, ...}
    DIR/images/<split>/NAME.jpg   one label file per image, same stem:
    DIR/labels/<split>/NAME.txt   one line per instance: class x1 y1 x2 y2 ... (polygon, 0-1)

Labelme (the paper's annotation tool) stores one JSON per image with ``shapes`` of ``label`` and
``points`` in pixels; :func:`labelme_to_yolo` turns each polygon into one YOLO-seg line.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import yaml
from numpy.typing import NDArray

from engine.classes import CLASSES, canonical_class
from engine.errors import InputError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")


@dataclass
class DatasetReport:
    """What :func:`validate_dataset` found: per split counts, per class instances, and every problem."""

    root: str
    names: list[str]
    images: dict[str, int] = field(default_factory=dict)
    instances: dict[str, int] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.errors

    def as_dict(self) -> dict[str, Any]:
        return {
            "root": self.root,
            "names": self.names,
            "images": self.images,
            "instances": self.instances,
            "errors": self.errors,
            "ok": self.ok,
        }


def mask_polygon(
    mask: NDArray[np.bool_], epsilon_px: float = 1.0, min_part_area: float = 20.0, max_parts: int = 50
) -> NDArray[np.float64] | None:
    """The outer contour of ``mask`` as one (N, 2) polygon of pixel coordinates, simplified; None if < 3 points.

    An instance seen in pieces (an open door's two jambs when its lintel is out of view, a bin behind a
    chair leg) keeps its pieces (the ``max_parts`` largest whose contour area, ``cv2.contourArea``, is at least
    ``min_part_area``; the largest always): they are joined into one polygon by bridges between their nearest
    points, drawn there and back, as Ultralytics' own COCO converter does (``merge_multi_segment``). Filled
    (``cv2.fillPoly``), the polygon covers every piece; each bridge adds a 1-pixel line. The label then covers the
    whole instance rather than its largest piece.
    """
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    parts: list[NDArray[np.float64]] = []
    for k, c in enumerate(sorted(contours, key=cv2.contourArea, reverse=True)):
        if len(parts) == max_parts or (k > 0 and cv2.contourArea(c) < min_part_area):
            break
        c = cv2.approxPolyDP(c, epsilon_px, True).reshape(-1, 2)
        if len(c) >= 3:
            parts.append(c.astype(np.float64))
    if not parts:
        return None
    return parts[0] if len(parts) == 1 else _bridge(parts)


def _bridge(parts: list[NDArray[np.float64]]) -> NDArray[np.float64]:
    """Closed polygons -> one polygon: each piece in turn (the nearest next), entered and left at the point
    nearest the next piece; the way back runs over the same bridges, so even-odd filling cancels them out."""
    order, rest = [parts[0]], parts[1:]
    while rest:
        last = order[-1]
        k = min(range(len(rest)), key=lambda i: float(np.min(np.linalg.norm(last[:, None] - rest[i][None], axis=2))))
        order.append(rest.pop(k))
    out: list[NDArray[np.float64]] = []
    back: list[list[NDArray[np.float64]]] = []
    entry = 0
    for k, piece in enumerate(order):
        ring = np.roll(piece, -entry, axis=0)
        if k + 1 == len(order):
            out += [ring, ring[:1]]
            break
        d = np.linalg.norm(ring[:, None] - order[k + 1][None], axis=2)
        x, e = np.unravel_index(int(np.argmin(d)), d.shape)
        out.append(ring[: x + 1])  # to the bridge, across it into the next piece ...
        back.append([ring[x:], ring[:1]])  # ... and, once every later piece is drawn, the rest of this one
        entry = int(e)
    for tail in reversed(back):
        out += tail
    return np.concatenate(out)


def dataset_names(data: dict[str, Any], path: Path) -> list[str]:
    """The class names of a parsed data.yaml (``names`` as a list or an {id: name} map numbered from 0)."""
    names = data.get("names")
    if isinstance(names, dict):
        keys = sorted(names)
        if keys != list(range(len(keys))):
            raise InputError(f"{path}: names must be numbered 0..{len(keys) - 1}, got ids {keys}")
        return [str(names[k]) for k in keys]
    if isinstance(names, list) and names:
        return [str(n) for n in names]
    raise InputError(f"{path}: expected 'names' as a list or {{id: name}} map, got {names!r}")


def check_label_line(line: str, nc: int) -> str | None:
    """Why one YOLO-seg label line is wrong, or None when it is a class id and a polygon of >= 3 points in 0-1."""
    parts = line.split()
    try:
        cls = int(parts[0])
    except ValueError:
        return f"class id {parts[0]!r} is not an integer"
    if not 0 <= cls < nc:
        return f"class id {cls} out of range 0..{nc - 1}"
    try:
        coords = np.array([float(v) for v in parts[1:]], dtype=np.float64)
    except ValueError:
        return "coordinates are not numbers"
    if len(coords) % 2:
        return f"odd number of coordinates ({len(coords)}): expected x y pairs"
    if len(coords) < 6:
        return f"polygon has {len(coords) // 2} points: at least 3 needed"
    if not np.all(np.isfinite(coords)) or coords.min() < 0.0 or coords.max() > 1.0:
        return f"coordinates must be normalised to [0, 1], got range [{coords.min():.3g}, {coords.max():.3g}]"
    xy = coords.reshape(-1, 2)
    area = 0.5 * abs(float(np.dot(xy[:, 0], np.roll(xy[:, 1], 1)) - np.dot(xy[:, 1], np.roll(xy[:, 0], 1))))
    if area <= 0.0:
        return "polygon has zero area"
    return None


def labels_dir(img_dir: Path) -> Path | None:
    """``.../images/split`` -> ``.../labels/split`` (the last ``images`` part, as ultralytics maps it)."""
    parts = list(img_dir.parts)
    if "images" not in parts:
        return None
    k = len(parts) - 1 - parts[::-1].index("images")
    parts[k] = "labels"
    return Path(*parts)


def _images(img_dir: Path) -> list[Path]:
    """The images of one split folder, by name (what :func:`validate_dataset` checks and ultralytics reads)."""
    return sorted(p for p in img_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def validate_dataset(root: str | Path, expect_classes: tuple[str, ...] | None = CLASSES) -> DatasetReport:
    """Check a YOLO-seg dataset folder; every problem found is listed in ``report.errors`` (path: what).

    Raises :class:`engine.errors.InputError` only when ``data.yaml`` itself is missing or unreadable.
    With ``expect_classes`` the class names must be those (in that order), so ids mean what the detector says.
    """
    root = Path(root)
    data_yaml = root / "data.yaml" if root.is_dir() else root
    if not data_yaml.is_file():
        raise InputError(f"expected a dataset folder holding data.yaml, got {str(root)!r}")
    try:
        data = yaml.safe_load(data_yaml.read_text())
    except yaml.YAMLError as e:
        raise InputError(f"{data_yaml}: not valid YAML: {e}") from e
    if not isinstance(data, dict):
        raise InputError(f"{data_yaml}: expected a mapping with path/train/val/names")
    names = dataset_names(data, data_yaml)
    base = Path(str(data.get("path") or data_yaml.parent))
    if not base.is_absolute():
        base = data_yaml.parent / base
    if not base.is_dir():
        base = data_yaml.parent  # a dataset moved since it was written: resolve splits beside data.yaml
    report = DatasetReport(str(base), names, instances=dict.fromkeys(names, 0))
    if expect_classes is not None:
        try:
            canon = [canonical_class(n) for n in names]
        except InputError as e:
            report.errors.append(f"{data_yaml}: {e}")
            canon = names
        if tuple(canon) != tuple(expect_classes):
            report.errors.append(f"{data_yaml}: class names {names} are not semmap's classes {list(expect_classes)}")
    for split in ("train", "val"):
        if split not in data:
            report.errors.append(f"{data_yaml}: no '{split}' entry")
            continue
        img_dir = base / str(data[split])
        if not img_dir.is_dir():
            report.errors.append(f"{img_dir}: {split} image folder missing")
            continue
        label_dir = labels_dir(img_dir)
        if label_dir is None or not label_dir.is_dir():
            report.errors.append(f"{img_dir}: no labels folder (expected .../labels/<split> beside .../images/<split>)")
            continue
        images = _images(img_dir)
        report.images[split] = len(images)
        if not images:
            report.errors.append(f"{img_dir}: no images")
        stems = {p.stem for p in images}
        if len(stems) < len(images):
            seen: dict[str, str] = {}
            for p in images:
                if p.stem in seen:
                    report.errors.append(f"{p}: same name as {seen[p.stem]}: both would read {p.stem}.txt")
                seen.setdefault(p.stem, p.name)
        for lbl in sorted(label_dir.glob("*.txt")):
            if lbl.stem not in stems:
                report.errors.append(f"{lbl}: label without an image (missing {img_dir / lbl.stem}.jpg)")
                continue
            for k, line in enumerate(lbl.read_text().splitlines(), 1):
                if not line.strip():
                    continue
                why = check_label_line(line, len(names))
                if why:
                    report.errors.append(f"{lbl}:{k}: {why}")
                else:
                    report.instances[names[int(line.split()[0])]] += 1
    return report


def labelme_to_yolo(labelme_json: str | Path, classes: tuple[str, ...] = CLASSES) -> tuple[str, list[str]]:
    """One Labelme JSON file to (image file name, YOLO-seg lines).

    Polygon shapes become ``class x1 y1 ...`` normalised by the image size the JSON records;
    rectangles become 4-point polygons; labels go through :func:`engine.classes.canonical_class`
    (so ``door_1`` is a door). Other shape types (points, lines, circles) are an error.
    """
    p = Path(labelme_json)
    try:
        doc = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise InputError(f"{p}: expected a Labelme JSON file: {e}") from e
    try:
        w, h = float(doc["imageWidth"]), float(doc["imageHeight"])
        shapes = doc["shapes"]
        image = str(doc.get("imagePath") or p.with_suffix(".jpg").name)
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(f"{p}: Labelme JSON needs imageWidth, imageHeight and shapes: missing {e}") from e
    if w <= 0 or h <= 0:
        raise InputError(f"{p}: image size must be positive, got {w} x {h}")
    lines = []
    for i, s in enumerate(shapes):
        kind = s.get("shape_type") or "polygon"
        pts = np.asarray(s.get("points", []), dtype=np.float64).reshape(-1, 2)
        if kind == "rectangle" and len(pts) == 2:
            (x0, y0), (x1, y1) = pts
            pts = np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]])
        elif kind != "polygon":
            raise InputError(f"{p}: shape {i} is a {kind!r}; expected polygon or rectangle")
        if len(pts) < 3:
            raise InputError(f"{p}: shape {i} ({s.get('label')!r}) has {len(pts)} points; a polygon needs 3")
        try:
            cls = classes.index(canonical_class(str(s.get("label", ""))))
        except InputError as e:
            raise InputError(f"{p}: shape {i}: {e}") from e
        norm = np.clip(pts / (w, h), 0.0, 1.0)
        lines.append(f"{cls} " + " ".join(f"{v:.6f}" for v in norm.ravel()))
    return Path(image).name, lines


def convert_labelme_folder(src: str | Path, out_labels: str | Path) -> dict[str, int]:
    """Every ``*.json`` in ``src`` to ``out_labels/<image stem>.txt``; returns counts of files and instances."""
    src, out = Path(src), Path(out_labels)
    files = sorted(src.glob("*.json"))
    if not files:
        raise InputError(f"{src}: no Labelme .json files")
    out.mkdir(parents=True, exist_ok=True)
    n = 0
    for f in files:
        image, lines = labelme_to_yolo(f)
        (out / f"{Path(image).stem}.txt").write_text("\n".join(lines) + ("\n" if lines else ""))
        n += len(lines)
    return {"files": len(files), "instances": n}


def pack_dataset(
    src: str | Path,
    out: str | Path,
    imgsz: int = 320,
    quality: int = 85,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """A smaller copy of a valid dataset for another machine: images shrunk to ``imgsz`` on the long side.

    A trainer at ``--imgsz`` letterboxes every image to that size anyway, so shrinking beforehand loses only
    what JPEG at ``quality`` loses (640x480 simulated frames: 86 KB each, about 13 KB at 320 and quality 85).
    Labels are normalised polygons and are copied unchanged. The new ``data.yaml`` has no ``path``: the
    splits resolve beside it wherever the folder is moved; only ``train`` and ``val`` are copied (a ``test``
    split or other keys are not). Refuses a dataset with problems (see :func:`validate_dataset`) and an
    ``out`` that exists and is not empty (a half-written earlier try included).
    """
    import cv2

    if imgsz < 32:
        raise InputError(f"imgsz must be at least 32, got {imgsz}")
    if not 1 <= quality <= 100:
        raise InputError(f"quality must be in 1..100, got {quality}")
    report = validate_dataset(src, expect_classes=None)
    if not report.ok:
        raise InputError(
            f"{src}: {len(report.errors)} problem(s), first: {report.errors[0]} (see `semmap model dataset validate`)"
        )
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise InputError(f"{out} exists and is not empty; choose another --out")
    data_yaml = Path(src) / "data.yaml" if Path(src).is_dir() else Path(src)
    data = yaml.safe_load(data_yaml.read_text())
    base = Path(report.root)
    jobs: list[tuple[str, Path, Path | None]] = []
    for split in ("train", "val"):
        img_dir = base / str(data[split])
        lbl_dir = labels_dir(img_dir)
        for p in _images(img_dir):
            lbl = lbl_dir / f"{p.stem}.txt" if lbl_dir is not None else None
            jobs.append((split, p, lbl if lbl is not None and lbl.is_file() else None))
    for split in ("train", "val"):
        (out / "images" / split).mkdir(parents=True, exist_ok=True)
        (out / "labels" / split).mkdir(parents=True, exist_ok=True)
    nbytes = 0
    written = dict.fromkeys(("train", "val"), 0)
    for k, (split, img_path, lbl) in enumerate(jobs, 1):
        img = cv2.imread(str(img_path), cv2.IMREAD_COLOR)
        if img is None:
            raise InputError(f"{img_path}: not a readable image")
        h, w = img.shape[:2]
        s = imgsz / max(h, w)
        if s < 1.0:
            img = cv2.resize(img, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:
            raise InputError(f"{img_path}: could not encode it as JPEG")
        (out / "images" / split / f"{img_path.stem}.jpg").write_bytes(buf.tobytes())
        written[split] += 1
        nbytes += len(buf)
        if lbl is not None:
            text = lbl.read_bytes()
            (out / "labels" / split / lbl.name).write_bytes(text)
            nbytes += len(text)
        if progress:
            progress(k, len(jobs))
    data_out = {"train": "images/train", "val": "images/val", "names": dict(enumerate(report.names))}
    (out / "data.yaml").write_text(yaml.safe_dump(data_out, sort_keys=False))
    return {
        "images": written,
        "instances": report.instances,
        "imgsz": imgsz,
        "quality": quality,
        "bytes": nbytes,
        "out": str(out),
    }
