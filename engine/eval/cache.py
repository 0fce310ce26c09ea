"""``semmap eval --cache DIR``: keep each building's rendered frames and each model's detections on disk.

Rendering and detection are almost all of an evaluation's time (buildings 1-5 with the model, 2 workers: 726 s
of render + detect against 25 s of mapping for every method together). With ``--cache`` the first run writes
what it rendered and detected; a later run of the same buildings (another registrar setting, a sweep, a
change in ``engine/registration``) reads them back and only maps and scores.

Layout, one directory per building and frame source, one per detector inside it::

    DIR/v1-seed3-default-320x240-all/        a recorded sequence (``engine.sim.sequence``: meta.json, frames/)
    DIR/v1-seed3-default-320x240-all/det-<sha256 of the model file without its metadata, 16 hex>/
        meta.json                            model path, conf, iou, max_det, frames
        000000.npz                           class_ids, scores, xyxy, masks (np.packbits over H x W)

A directory is written under a temporary name and renamed once complete, so a crash or Ctrl-C never leaves a
partial entry that a later run would trust; a stale temporary directory is removed by the next run that
writes the same entry. Depth is stored as 16-bit millimetres, which is what the simulated camera produces
(``SimRun.frames`` already rounds it so), so a cached run maps exactly the frames an uncached one would.

Detections are stored at the lowest score threshold a run needs, or lower (:data:`CACHE_CONF`); each run then
applies its own thresholds. Greedy NMS keeps the same boxes above a threshold whatever lower threshold it
started from, so this equals detecting at the run's own thresholds unless a frame has more than ``max_det``
candidates (100 by default; the simulated frames have a handful).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import zipfile
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from engine.classes import CLASSES
from engine.detections import Detections
from engine.errors import InputError
from engine.sim.run import SimFrame
from engine.sim.sequence import frame_arrays, load_meta, replay

CACHE_VERSION = 1
CACHE_CONF = 0.1
"""Detections are cached at this score threshold, or at a run's own if it is lower."""


def frames_key(seed: int, noise: str, width: int, height: int, max_frames: int | None) -> str:
    return f"v{CACHE_VERSION}-seed{seed}-{noise}-{width}x{height}-{'all' if max_frames is None else max_frames}"


_ONNX_METADATA_FIELD = 14  # ModelProto.metadata_props
_TUNING_KEYS = frozenset({"semmap_conf", "semmap_conf_note", "semmap_confirm", "semmap_confirm_note"})
"""Metadata that changes no detection (``semmap model set-conf`` / ``set-confirm`` / ``apply-sweep``)."""


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        b = buf[i]
        i += 1
        value |= (b & 0x7F) << shift
        if b < 0x80:
            return value, i
        shift += 7


def _fields(buf: bytes) -> Iterator[tuple[int, int, int, int]]:
    """(field number, start, payload start, end) of each top-level protobuf field; ValueError when malformed."""
    i = 0
    while i < len(buf):
        start = i
        tag, i = _varint(buf, i)
        wire, body = tag & 7, i
        if wire == 0:
            _v, i = _varint(buf, i)
        elif wire == 1:
            i += 8
        elif wire == 2:
            n, body = _varint(buf, i)
            i = body + n
        elif wire == 5:
            i += 4
        else:
            raise ValueError(f"wire type {wire}")
        if i > len(buf):
            raise ValueError("truncated")
        yield tag >> 3, start, body, i


def model_sha256(path: str | Path) -> str:
    """SHA-256 of an ONNX file without its tuning metadata (:data:`_TUNING_KEYS`): the same weights, graph and
    class names give the same key after ``semmap model apply-sweep`` or ``set-conf`` rewrite the thresholds, which
    change no detection. A file that is not a well-formed protobuf is hashed whole."""
    buf = Path(path).read_bytes()
    h = hashlib.sha256()
    try:
        for field_no, start, body, end in _fields(buf):
            if field_no == _ONNX_METADATA_FIELD:
                entry = buf[body:end]  # StringStringEntryProto: 1 key, 2 value
                keys = [entry[b:e] for f, _s, b, e in _fields(entry) if f == 1]
                if keys and keys[0].decode("utf-8", "replace") in _TUNING_KEYS:
                    continue
            h.update(buf[start:end])
    except (IndexError, ValueError):
        return "file-" + hashlib.sha256(buf).hexdigest()
    return h.hexdigest()


def runtime_id() -> dict[str, Any]:
    """What besides the model decides its INT8 output: onnxruntime's version and the CPU's 8-bit kernels."""
    import platform

    import onnxruntime as ort

    from engine.detect.onnx_detector import cpu_has_vnni

    return {"onnxruntime": ort.__version__, "machine": platform.machine(), "vnni": cpu_has_vnni()}


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _fresh_tmp(where: Path, name: str) -> Path:
    """``where/name.tmp-<pid>``, new and empty; leftovers of the same entry by processes no longer running removed
    (another live writer's are left alone: the first to finish publishes)."""
    for stale in where.glob(name + ".tmp-*"):
        pid = stale.name.rsplit("-", 1)[-1]
        if pid.isdigit() and int(pid) != os.getpid() and _alive(int(pid)):
            continue
        shutil.rmtree(stale, ignore_errors=True)
    tmp = where / f"{name}.tmp-{os.getpid()}"
    tmp.mkdir(parents=True)
    return tmp


def _remove(entry: Path) -> None:
    """Delete a cache entry, its meta.json first, so that an interrupted delete leaves nothing that looks valid."""
    (entry / "meta.json").unlink(missing_ok=True)
    shutil.rmtree(entry, ignore_errors=True)


def _publish(tmp: Path, final: Path, valid: Callable[[], bool]) -> None:
    """Rename a completed temporary directory into place. An invalid entry there (stale, torn) is replaced; a valid
    one means a concurrent writer of the same entry finished first, and this copy is dropped."""
    if final.exists() and not valid():
        _remove(final)
    try:
        os.rename(tmp, final)
    except OSError:
        if not valid():
            raise
        shutil.rmtree(tmp, ignore_errors=True)


def ensure_cache_dir(root: str | Path) -> Path:
    """``root``, created if missing; InputError when it is a file or cannot be created."""
    path = Path(root)
    if path.exists() and not path.is_dir():
        raise InputError(f"--cache {path}: not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"--cache {path}: cannot create it ({exc.strerror})") from exc
    return path


class FrameCache:
    """The frames of one building (seed, noise, resolution, frame limit) under ``root``. ``fingerprint`` names
    what they were rendered from (world, patrol, noise settings: ``harness.run_building`` hashes them); an entry
    with another one is stale and rendered again."""

    def __init__(
        self,
        root: str | Path,
        seed: int,
        noise: str,
        width: int,
        height: int,
        max_frames: int | None,
        fingerprint: str = "",
    ):
        self.root = ensure_cache_dir(root)
        self.dir = self.root / frames_key(seed, noise, width, height, max_frames)
        self.fingerprint = fingerprint

    @property
    def complete(self) -> bool:
        try:
            meta = load_meta(self.dir)
        except InputError:
            return False
        return bool(meta.get("complete")) and meta.get("fingerprint", "") == self.fingerprint

    def frames(self, render: Callable[[], Iterable[SimFrame]], meta: dict[str, Any]) -> Iterator[SimFrame]:
        """The cached frames if complete; else ``render()``'s, written to the cache as they pass. ``meta``: the
        run's ``sequence_meta``."""
        if self.complete:
            yield from replay(self.dir)
            return
        tmp = _fresh_tmp(self.root, self.dir.name)
        (tmp / "frames").mkdir()
        n = 0
        for frame in render():
            np.savez_compressed(tmp / "frames" / f"{frame.index:06d}.npz", **frame_arrays(frame))
            n += 1
            yield frame
        full = {**meta, "frames": n, "complete": True, "fingerprint": self.fingerprint}
        (tmp / "meta.json").write_text(json.dumps(full, indent=2) + "\n")
        _publish(tmp, self.dir, lambda: self.complete)


class DetectionCache:
    """One model's detections on one building's frames (inside the building's :class:`FrameCache` directory)."""

    def __init__(
        self, frames: FrameCache, model_path: str | Path, conf: float, iou: float, max_det: int,
        exclusive: Sequence[str] = (), slicing: str | None = None,
    ):
        """``exclusive``: the classes whose masks the detector made exclusive (``OnnxDetector.exclusive_classes``);
        ``slicing``: the detector's ``Slicing`` (its ``repr``, every field), None when it ran on whole frames only."""
        self.sha = model_sha256(model_path)
        self.runtime = runtime_id()
        self.frames = frames
        self.exclusive = sorted(exclusive)
        self.slicing = slicing
        tag = hashlib.sha256(",".join(self.exclusive).encode()).hexdigest()[:8] if self.exclusive else ""
        stag = hashlib.sha256(slicing.encode()).hexdigest()[:8] if slicing else ""
        self.dir = frames.dir / f"det-{self.sha[:16]}{'-excl' + tag if tag else ''}{'-sliced' + stag if stag else ''}"
        self.model_path, self.conf, self.iou, self.max_det = str(model_path), conf, iou, max_det

    def usable(self) -> bool:
        """Complete, from this file, at or below ``conf``, with the same NMS settings."""
        try:
            meta = json.loads((self.dir / "meta.json").read_text())
        except (OSError, json.JSONDecodeError):
            return False
        return (
            meta.get("sha256") == self.sha
            and meta.get("runtime") == self.runtime
            and float(meta.get("conf", 2.0)) <= self.conf + 1e-9
            and meta.get("iou") == self.iou
            and meta.get("max_det") == self.max_det
            and sorted(meta.get("exclusive_masks", [])) == self.exclusive
            and meta.get("slicing") == self.slicing
        )

    def read(self, index: int, shape: tuple[int, int]) -> Detections:
        f = self.dir / f"{index:06d}.npz"
        try:
            z = np.load(f)
        except (OSError, ValueError, zipfile.BadZipFile) as exc:
            raise InputError(f"{f}: unreadable cached detections ({exc}); delete {self.dir} and run again") from exc
        n = len(z["scores"])
        h, w = shape
        masks = np.unpackbits(z["masks"], axis=1, count=h * w).reshape(n, h, w).astype(bool)
        return Detections(tuple(CLASSES[i] for i in z["class_ids"]), z["scores"], z["xyxy"], masks)

    def writer(self) -> tuple[Callable[[int, Detections], None], Callable[[int], None]]:
        """(write(index, detections), finish(frames)): detections written to a temporary directory beside the
        building's, moved into it by ``finish``, which must come after the building's frames are complete (the
        frame source publishes them when it is exhausted)."""
        root = self.frames.root
        root.mkdir(parents=True, exist_ok=True)
        tmp = _fresh_tmp(root, f"{self.frames.dir.name}.{self.dir.name}")

        def write(index: int, det: Detections) -> None:
            n, h, w = det.masks.shape
            np.savez_compressed(
                tmp / f"{index:06d}.npz",
                class_ids=np.array([CLASSES.index(c) for c in det.class_names], np.uint8),
                scores=det.scores.astype(np.float32),
                xyxy=det.xyxy.astype(np.float32),
                masks=np.packbits(det.masks.reshape(n, h * w), axis=1),
            )

        def finish(frames: int) -> None:
            meta = {
                "sha256": self.sha, "model": self.model_path, "conf": self.conf, "iou": self.iou,
                "max_det": self.max_det, "frames": frames, "runtime": self.runtime,
                "exclusive_masks": self.exclusive, "slicing": self.slicing,
            }  # fmt: skip
            (tmp / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")
            if not self.frames.complete:
                raise InputError(f"{self.frames.dir}: frames incomplete; detections not cached")
            _publish(tmp, self.dir, self.usable)  # an entry at a higher threshold or from another runtime: replaced

        return write, finish
