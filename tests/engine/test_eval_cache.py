"""``semmap eval --cache``: a cached run scores exactly what an uncached one does, and is not trusted half-written."""

from __future__ import annotations

import json
import os
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from engine.detect import onnx_detector
from engine.errors import InputError
from engine.eval import EvalConfig, Variant, run_building
from engine.eval.cache import DetectionCache, FrameCache, _fresh_tmp, model_sha256
from engine.eval.harness import frame_cache
from engine.sim import RobotConfig, generate_world, make_run, noise_preset
from engine.sim.run import SimRun

FRAMES = 60
_TIMES = {"seconds", "render_and_detect_s", "map_s"}


def _scores(r: dict[str, Any]) -> dict[str, Any]:
    """A building's result without its timings."""
    return {k: v for k, v in r.items() if k not in _TIMES}


def _no_rendering(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*_a: Any, **_k: Any) -> Any:
        raise AssertionError("rendered although the cache holds the frames")

    monkeypatch.setattr(SimRun, "frames", refuse)


def test_oracle_run_from_the_cache_equals_the_rendered_run(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    cfg = EvalConfig(seeds=(1,), methods=("semmap", "distance"), max_frames=FRAMES, workers=1)
    plain = run_building(1, cfg)  # renders without shading, as the oracle needs no colour
    first = run_building(1, replace(cfg, cache=str(tmp_path)))  # renders shaded, writes
    entry = frame_cache(1, replace(cfg, cache=str(tmp_path)))
    assert entry.complete and len(list((entry.dir / "frames").glob("*.npz"))) == FRAMES
    _no_rendering(monkeypatch)
    second = run_building(1, replace(cfg, cache=str(tmp_path)))
    assert _scores(plain) == _scores(first) == _scores(second)
    assert plain["methods"]["semmap"]["overall"]["landmarks"] >= 1  # something was mapped and compared
    # The oracle gets no weak evidence, even where a threshold leaves detections below it.
    strict = replace(cfg, cache=str(tmp_path), conf=0.9)
    assert _scores(run_building(1, strict)) == _scores(run_building(1, replace(strict, weak_conf=1.0)))


def test_a_stale_or_torn_entry_is_rendered_again_and_replaced(tmp_path: Path) -> None:
    cfg = EvalConfig(seeds=(3,), methods=("semmap",), max_frames=20, workers=1, cache=str(tmp_path))
    first = run_building(3, cfg)
    (entry,) = tmp_path.iterdir()
    meta = json.loads((entry / "meta.json").read_text())
    good = meta["fingerprint"]
    meta["fingerprint"] = "rendered by an older simulator"
    (entry / "meta.json").write_text(json.dumps(meta))
    assert _scores(run_building(3, cfg)) == _scores(first)
    assert json.loads((entry / "meta.json").read_text())["fingerprint"] == good  # replaced, not kept
    (entry / "frames" / "000005.npz").write_bytes(b"torn")  # a frame damaged after the entry was published
    with pytest.raises(InputError, match=r"000005\.npz: unreadable frame"):
        run_building(3, cfg)
    # Another process's temporary directory for the same entry is left alone while it runs.
    live = tmp_path / f"{entry.name}.tmp-{os.getppid()}"
    live.mkdir()
    dead = tmp_path / f"{entry.name}.tmp-999999999"
    dead.mkdir()
    _fresh_tmp(tmp_path, entry.name)
    assert live.exists() and not dead.exists()


def test_an_interrupted_run_leaves_nothing_that_a_later_run_trusts(tmp_path: Path) -> None:
    cfg = EvalConfig(seeds=(2,), methods=("semmap",), max_frames=FRAMES, workers=1, cache=str(tmp_path))
    entry = frame_cache(2, cfg)
    run = make_run(generate_world(2), RobotConfig(width=320, height=240), noise_preset("default"), 2)
    frames = entry.frames(lambda: run.frames(shade=True, max_frames=FRAMES), {"world_seed": 2})
    for k, _f in enumerate(frames):
        if k == 10:
            break  # a crash or Ctrl-C mid-building
    frames.close()
    assert not entry.complete and not entry.dir.exists()
    run_building(2, cfg)  # writes the entry again, from the start, and clears the leftover
    assert entry.complete and len(list((entry.dir / "frames").glob("*.npz"))) == FRAMES
    assert [p.name for p in tmp_path.iterdir()] == [entry.dir.name]


@pytest.mark.slow
def test_model_detections_are_cached_once_and_reused_at_other_thresholds(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The model's detections are stored at the cache's low threshold; runs at the model's own thresholds and at
    --conf 0.3 read them back and score what uncached runs score."""
    base = EvalConfig(seeds=(1,), methods=("semmap", "naive"), detector="model", max_frames=FRAMES, workers=1)
    plain_own, plain_03 = run_building(1, base), run_building(1, replace(base, conf=0.3))
    cached = replace(base, cache=str(tmp_path))
    first = run_building(1, cached)
    (det_dir,) = frame_cache(1, cached).dir.glob("det-*")
    meta = json.loads((det_dir / "meta.json").read_text())
    assert meta["conf"] == 0.1 and meta["frames"] == FRAMES
    _no_rendering(monkeypatch)
    monkeypatch.setattr(onnx_detector.OnnxDetector, "__call__", lambda *_a: pytest.fail("detected again"))
    again_own = run_building(1, cached)
    again_03 = run_building(1, replace(cached, conf=0.3))
    assert _scores(plain_own) == _scores(first) == _scores(again_own)
    assert _scores(plain_03) == _scores(again_03)
    # A weak-evidence variant runs as the same setting given to the whole run.
    swept = run_building(1, replace(cached, variants=(Variant(weak_conf=1.0), Variant(weak_conf=0.2))))
    without = run_building(1, replace(cached, weak_conf=1.0))
    assert swept["methods"]["semmap@w1"] == without["methods"]["semmap"]
    assert swept["methods"]["semmap@w0.2"] == swept["methods"]["semmap"]  # the default floor is 0.2
    # More detections pass 0.3 than the model's own thresholds (0.45-0.8), and the cache holds both.
    raw = [r["methods"]["naive"]["overall"]["raw_detections"] for r in (again_own, again_03)]
    assert raw[1] > raw[0] > 0


def test_detections_cached_at_a_higher_threshold_are_not_used_for_a_lower_one(tmp_path: Path) -> None:
    entry = FrameCache(tmp_path, 1, "default", 320, 240, FRAMES)
    entry.dir.mkdir(parents=True)
    model = Path("models/weights/msyolo-320-int8.onnx")
    dc = DetectionCache(entry, model, conf=0.3, iou=0.7, max_det=100, exclusive=("rubbish_bin", "bench"))
    dc.dir.mkdir()
    meta = {"sha256": dc.sha, "conf": 0.3, "iou": 0.7, "max_det": 100, "frames": FRAMES, "runtime": dc.runtime,
            "exclusive_masks": ["bench", "rubbish_bin"]}  # fmt: skip
    (dc.dir / "meta.json").write_text(json.dumps(meta))
    assert dc.usable()
    (dc.dir / "meta.json").write_text(json.dumps({**meta, "exclusive_masks": ["rubbish_bin"]}))
    assert not dc.usable()  # masks exclusive for other classes are other detections
    overlapping = DetectionCache(entry, model, conf=0.3, iou=0.7, max_det=100)
    assert overlapping.dir != dc.dir  # and live beside them
    (dc.dir / "meta.json").write_text(json.dumps(meta))
    excl = ("bench", "rubbish_bin")
    assert not DetectionCache(entry, model, conf=0.2, iou=0.7, max_det=100, exclusive=excl).usable()  # lower scores
    assert not DetectionCache(entry, model, conf=0.3, iou=0.5, max_det=100, exclusive=excl).usable()  # other NMS
    (dc.dir / "meta.json").write_text(json.dumps({**meta, "runtime": {**dc.runtime, "onnxruntime": "0.1"}}))
    assert not dc.usable()  # detected by another onnxruntime (or CPU kind): INT8 output may differ
    other = Path("models/weights/yolov8n-seg-320-int8.onnx")
    assert DetectionCache(entry, other, conf=0.3, iou=0.7, max_det=100, exclusive=excl).dir != dc.dir  # the file's hash


def test_detections_are_keyed_by_the_models_weights_not_its_tuned_metadata(tmp_path: Path) -> None:
    """``semmap model set-conf`` / ``apply-sweep`` rewrite a file's metadata only: its cached detections stay
    valid. A changed byte anywhere else is another model."""
    import hashlib
    import shutil

    from app.cli import main

    model = shutil.copy("models/weights/msyolo-320-int8.onnx", tmp_path / "m.onnx")
    before, file_before = model_sha256(model), hashlib.sha256(Path(model).read_bytes()).hexdigest()
    assert main(["model", "set-conf", str(model), "0.55"]) == 0
    assert hashlib.sha256(Path(model).read_bytes()).hexdigest() != file_before  # the file did change
    assert model_sha256(model) == before
    data = bytearray(Path(model).read_bytes())
    data[len(data) // 2] ^= 0xFF  # somewhere in the weights
    Path(model).write_bytes(bytes(data))
    assert model_sha256(model) != before


def test_a_cache_path_that_is_a_file_is_refused_before_any_work(tmp_path: Path) -> None:
    (tmp_path / "f").write_text("not a directory")
    with pytest.raises(InputError, match="not a directory"):
        EvalConfig(seeds=(1,), cache=str(tmp_path / "f"))
    EvalConfig(seeds=(1,), cache=str(tmp_path / "new" / "cache"))
    assert (tmp_path / "new" / "cache").is_dir()


def test_sliced_detections_are_cached_apart_from_whole_frame_ones(tmp_path: Path) -> None:
    """A run with ``--slices`` detects differently: its detections live in their own entry, keyed by every slicing
    field, and a whole-frame run never reads them (nor the other way round)."""
    from engine.detect.slicing import Slicing

    entry = FrameCache(tmp_path, 1, "default", 320, 240, FRAMES)
    entry.dir.mkdir(parents=True)
    model = Path("models/weights/msyolo-320-int8.onnx")
    whole = DetectionCache(entry, model, conf=0.1, iou=0.7, max_det=100)
    sliced = DetectionCache(entry, model, conf=0.1, iou=0.7, max_det=100, slicing=repr(Slicing()))
    other = DetectionCache(entry, model, conf=0.1, iou=0.7, max_det=100, slicing=repr(Slicing(max_side=96)))
    assert len({whole.dir, sliced.dir, other.dir}) == 3
    sliced.dir.mkdir()
    meta = {"sha256": sliced.sha, "conf": 0.1, "iou": 0.7, "max_det": 100, "frames": FRAMES,
            "runtime": sliced.runtime, "exclusive_masks": [], "slicing": repr(Slicing())}  # fmt: skip
    (sliced.dir / "meta.json").write_text(json.dumps(meta))
    assert sliced.usable()
    (sliced.dir / "meta.json").write_text(json.dumps({**meta, "slicing": None}))
    assert not sliced.usable()


def test_eval_runs_the_model_sliced_and_refuses_slicing_the_oracle(tmp_path: Path) -> None:
    from engine.detect.slicing import Slicing

    base = EvalConfig(seeds=(1,), methods=("naive",), detector="model", max_frames=20, workers=1,
                      cache=str(tmp_path))  # fmt: skip
    whole = run_building(1, base)
    sliced = run_building(1, replace(base, slicing=Slicing()))
    dets = sorted(p.name for p in frame_cache(1, base).dir.glob("det-*"))
    assert len(dets) == 2 and any("-sliced" in d for d in dets)
    raw = [r["methods"]["naive"]["overall"]["raw_detections"] for r in (whole, sliced)]
    assert raw[0] > 0 and raw[1] != raw[0]  # the tiles find what the whole frame does not, or drop copies
    with pytest.raises(InputError, match="slicing needs a model"):
        EvalConfig(seeds=(1,), detector="oracle", slicing=Slicing())
