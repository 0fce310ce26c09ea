"""Latency of ONNX detectors on this CPU: model medians side by side in one run, with ratios to a baseline.

Each model is timed on the same letterboxed input (``session.run`` only: the network) and, end to end, on
a real frame (letterbox + network + decode + NMS + masks at frame size). Models are interleaved round by
round so that a noisy neighbour slows all of them alike (each round starts with one untimed run of the
model, as in a stream); medians and p95 are reported, never means. Sessions do not spin unless asked;
spinning sessions are timed one model after another (an idle spinning session slows the others).

``period_ms`` > 0 times a paced stream instead, one model after another: no untimed run, and before each
timed call the CPU idles for what is left of the period after that model's previous call (a camera at
1000 / period_ms Hz with nothing else to do). Measured on this 2-core VM, an idle gap makes the next run
markedly slower (MS-YOLO INT8 at 320, 2 threads: 15.3 ms back to back, 19.3 ms at 30 Hz; spinning 10.7
and 14.9 ms): the idle cores are handed back and must be woken.
"""

from __future__ import annotations

import os
import re
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from engine.detect.onnx_detector import OnnxDetector, cpu_has_vnni
from engine.detect.slicing import Slicing


@dataclass(frozen=True)
class BenchCase:
    """One model file under a name (``msyolo-int8-320``) to time; ``slicing``: the detector runs sliced (its
    whole-detector time then holds every pass; the network time stays one pass)."""

    name: str
    path: Path
    slicing: Slicing | None = None


def baselines_by_size(names: Sequence[str]) -> dict[int, str]:
    """Input size -> the case name that is its YOLOv8n-seg FP32 baseline: ``yolov8n-seg-SIZE-fp32`` (the default
    cases' names) or ``yolov8n-seg-SIZE`` (a shipped file's stem); any other name is no baseline."""
    out = {}
    for n in names:
        m = re.fullmatch(r"yolov8n-seg-(\d+)(?:-fp32)?", n)
        if m:
            out[int(m[1])] = n
    return out


def bench_models(
    cases: Sequence[BenchCase],
    frame: NDArray[np.uint8],
    threads: int = 2,
    rounds: int = 50,
    warmup: int = 5,
    baselines: Mapping[int, str] | None = None,
    spin: bool = False,
    period_ms: float = 0.0,
) -> dict[str, Any]:
    """Time every case; returns ``{"models": {name: {...}}, "threads", "rounds", "cpu_count"}``.

    Per model: ``median_ms`` / ``p95_ms`` of the network alone, ``e2e_median_ms`` of the whole detector
    call on ``frame`` (RGB uint8 (H, W, 3)), detections on that frame, input size and precision.
    ``baselines`` maps an input size to the case name every model of that size is compared with:
    ``ratio_to_baseline`` = the model's network median / the baseline's (sizes without one get none).
    ``spin``: onnxruntime's worker threads busy-wait (see :class:`OnnxDetector`); ``period_ms``: see above.
    """
    if period_ms < 0:
        raise ValueError(f"period_ms must be >= 0, got {period_ms}")
    dets = {c.name: OnnxDetector(c.path, threads=threads, spin=spin, slicing=c.slicing) for c in cases}
    inputs = {n: d.preprocess(frame)[0] for n, d in dets.items()}
    net: dict[str, list[float]] = {n: [] for n in dets}
    e2e: dict[str, list[float]] = {n: [] for n in dets}
    interleaved = not spin and not period_ms
    if interleaved:
        for n, d in dets.items():
            _warm(d, inputs[n], frame, warmup)
        for _ in range(rounds):
            for n, d in dets.items():
                _time(d, inputs[n], frame, 1, 0.0, net[n], e2e[n])
    else:
        # One model at a time, as the service runs it: a spinning pool of an idle session steals the cores
        # from the next model (measured 2x slower interleaved), and a paced stream of one model keeps its
        # weights in cache between frames, which interleaving the others would not.
        for n, d in dets.items():
            time.sleep(0.5)  # the previous model's spinning threads go back to sleep
            _warm(d, inputs[n], frame, warmup)
            _time(d, inputs[n], frame, rounds, period_ms / 1e3, net[n], e2e[n])
    out: dict[str, Any] = {}
    for c in cases:
        d = dets[c.name]
        out[c.name] = {
            "path": str(c.path),
            "imgsz": d.input_size,
            "precision": d.info.metadata.get("semmap_precision", "unknown"),
            "weight_bits": d.info.metadata.get("semmap_weight_bits"),
            "median_ms": float(np.median(net[c.name])),
            "p95_ms": float(np.percentile(net[c.name], 95)),
            "e2e_median_ms": float(np.median(e2e[c.name])),
            "detections_on_frame": len(d(frame)),
            "slicing": None if c.slicing is None else c.slicing.spec,
        }
    base = dict(baselines or {})
    for r in out.values():
        ref = base.get(r["imgsz"])
        if ref in out:
            r["baseline"] = ref
            r["ratio_to_baseline"] = r["median_ms"] / out[ref]["median_ms"]
    return {"models": out, "threads": threads, "rounds": rounds, "spin": spin, "period_ms": period_ms,
            "interleaved": interleaved,
            "cpu_count": os.cpu_count(),
            "cpu_vnni": cpu_has_vnni(),
            "baselines": {str(k): v for k, v in base.items()}}


def _warm(d: OnnxDetector, x: NDArray[np.float32], frame: NDArray[np.uint8], n: int) -> None:
    for _ in range(n):
        d.run(x)
        d(frame)


def _time(
    d: OnnxDetector,
    x: NDArray[np.float32],
    frame: NDArray[np.uint8],
    rounds: int,
    period: float,
    net: list[float],
    e2e: list[float],
) -> None:
    """Append ``rounds`` network and whole-detector times (ms); ``period`` > 0 (s) paces the calls."""
    last_net = last_e2e = 0.0
    for _ in range(rounds):
        if period:
            time.sleep(max(0.0, period - last_net))
        else:
            # one untimed run first: a detector in a stream runs back to back with warm caches and arena; the
            # first run after another model's (cold, 100s of MB of activations at 640) measured up to 1.6x slower
            d.run(x)
        t0 = time.perf_counter()
        d.run(x)
        last_net = time.perf_counter() - t0
        if period:
            time.sleep(max(0.0, period - last_e2e))
        t1 = time.perf_counter()
        d(frame)
        last_e2e = time.perf_counter() - t1
        net.append(last_net * 1e3)
        e2e.append(last_e2e * 1e3)
