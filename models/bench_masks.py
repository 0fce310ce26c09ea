"""Whole-detector time with exclusive against overlapping masks, interleaved, on one cached eval building's frames.

    python -m models.bench_masks [--json OUT.json] [--cache out/evalcache] [--seed 6] [--frames 10-29]

Needs the building's frames in ``--cache`` (``semmap eval --seeds 6 --detector model --cache out/evalcache``); the
default frames 10-29 of building 6 show its two bins side by side, where exclusive masks have work to do. Prints
medians (ms, one onnxruntime thread) and their ratio, as JSON (also written to ``--json``)."""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from engine.detect.onnx_detector import OnnxDetector, default_model
from engine.eval import harness
from engine.sim.noise import noise_preset
from engine.sim.robot import RobotConfig
from engine.sim.run import make_run
from engine.sim.sequence import sequence_meta
from engine.sim.world import generate_world


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--json", metavar="PATH")
    p.add_argument("--cache", default="out/evalcache")
    p.add_argument("--seed", type=int, default=6)
    p.add_argument("--frames", default="10-29", help="first-last frame index")
    p.add_argument("--rounds", type=int, default=10)
    a = p.parse_args()
    lo, hi = (int(x) for x in a.frames.split("-"))
    cfg = harness.EvalConfig(seeds=(a.seed,), methods=("semmap",), detector="model", cache=a.cache, workers=1)
    fc = harness.frame_cache(a.seed, cfg)
    if not fc.complete:
        raise SystemExit(f"no cached frames of building {a.seed} in {a.cache}: run semmap eval --cache first")
    run = make_run(generate_world(a.seed), RobotConfig(width=cfg.width, height=cfg.height), noise_preset("default"),
                   a.seed)  # fmt: skip
    frames = [f.color for f in fc.frames(lambda: [], sequence_meta(run, "default")) if lo <= f.index <= hi]
    model = default_model()
    dets = {
        "exclusive": OnnxDetector(model, threads=1),
        "overlapping": OnnxDetector(model, threads=1, exclusive_masks=False),
    }
    times: dict[str, list[float]] = {k: [] for k in dets}
    for _ in range(a.rounds):
        for k, d in dets.items():
            for img in frames:
                t0 = time.perf_counter()
                d(img)
                times[k].append(time.perf_counter() - t0)
    med = {k: float(np.median(v)) * 1000 for k, v in times.items()}
    out = {
        "model": model.name,
        "frames": f"building {a.seed}, frames {lo}-{hi}, {cfg.width}x{cfg.height}",
        "threads": 1,
        "rounds": a.rounds,
        "median_ms": med,
        "ratio": med["exclusive"] / med["overlapping"],
    }
    text = json.dumps(out, indent=1)
    print(text)
    if a.json:
        with open(a.json, "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
