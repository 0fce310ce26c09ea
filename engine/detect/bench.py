"""Latency of ONNX detectors on this CPU: model medians side by side in one run, with ratios to a baseline.

Each model is timed on the same letterboxed input (``session.run`` only: the network) and, end to end, on
a real frame (letterbox + network + decode + NMS + masks at frame size). Models are interleaved round by
round so that a noisy neighbour slows all of them alike (each round starts with one untimed run of the
model, as in a stream); medians and p95 are reported, never means. Sessions do not spin between runs.
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from engine.detect.onnx_detector import OnnxDetector


@dataclass(frozen=True)
class BenchCase:
    """One model file under a name (``msyolo-int8-320``) to time."""

    name: str
    path: Path


def bench_models(
    cases: Sequence[BenchCase],
    frame: NDArray[np.uint8],
    threads: int = 2,
    rounds: int = 50,
    warmup: int = 5,
    baselines: Mapping[int, str] | None = None,
) -> dict[str, Any]:
    """Time every case; returns ``{"models": {name: {...}}, "threads", "rounds", "cpu_count"}``.

    Per model: ``median_ms`` / ``p95_ms`` of the network alone, ``e2e_median_ms`` of the whole detector
    call on ``frame`` (RGB uint8 (H, W, 3)), detections on that frame, input size and precision.
    ``baselines`` maps an input size to the case name every model of that size is compared with:
    ``ratio_to_baseline`` = the model's network median / the baseline's (sizes without one get none).
    """
    dets = {c.name: OnnxDetector(c.path, threads=threads) for c in cases}
    inputs = {n: d.preprocess(frame)[0] for n, d in dets.items()}
    for n, d in dets.items():
        for _ in range(warmup):
            d.run(inputs[n])
            d(frame)
    net: dict[str, list[float]] = {n: [] for n in dets}
    e2e: dict[str, list[float]] = {n: [] for n in dets}
    for _ in range(rounds):
        for n, d in dets.items():
            # one untimed run first: a detector in a stream runs back to back with warm caches and arena; the
            # first run after another model's (cold, 100s of MB of activations at 640) measured up to 1.6x slower
            d.run(inputs[n])
            t0 = time.perf_counter()
            d.run(inputs[n])
            t1 = time.perf_counter()
            d(frame)
            t2 = time.perf_counter()
            net[n].append((t1 - t0) * 1e3)
            e2e[n].append((t2 - t1) * 1e3)
    out: dict[str, Any] = {}
    for c in cases:
        d = dets[c.name]
        out[c.name] = {
            "path": str(c.path),
            "imgsz": d.input_size,
            "precision": d.info.metadata.get("semmap_precision", "unknown"),
            "median_ms": float(np.median(net[c.name])),
            "p95_ms": float(np.percentile(net[c.name], 95)),
            "e2e_median_ms": float(np.median(e2e[c.name])),
            "detections_on_frame": len(d(frame)),
        }
    base = dict(baselines or {})
    for r in out.values():
        ref = base.get(r["imgsz"])
        if ref in out:
            r["baseline"] = ref
            r["ratio_to_baseline"] = r["median_ms"] / out[ref]["median_ms"]
    return {"models": out, "threads": threads, "rounds": rounds, "cpu_count": os.cpu_count(),
            "baselines": {str(k): v for k, v in base.items()}}
