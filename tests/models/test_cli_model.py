"""`semmap model ...` in the runtime environment: dataset commands, the hand-over to the training env."""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from app.cli import main
from app.cli.model import handed_over
from engine.classes import CLASSES
from engine.detect import validate_dataset


def test_arguments_are_handed_to_the_training_env_as_given(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """The training environment's command gets the user's arguments untouched (its module parses them with the
    same definitions), after they were checked here."""
    handed: list[list[str]] = []
    monkeypatch.setattr("app.cli.model._run_in_train_env", lambda module, argv: handed.append([module, *argv]) or 0)
    argv = ["--weights", "a.onnx", "b.pt", "--data", str(tmp_path), "--json", "-", "--imgsz=320"]
    assert main(["model", "eval", *argv]) == 0
    assert handed == [["evaluate", *argv]]
    with pytest.raises(SystemExit) as e:  # refused here, before anything is handed over
        main(["model", "eval", "--no-such-option"])
    assert e.value.code == 2 and len(handed) == 1


def test_model_commands_are_handed_the_words_after_the_action() -> None:
    ns = argparse.Namespace(command_line=("model", "train", "--data", "model"), model_command="train")
    assert handed_over(ns) == ["--data", "model"]
    ns = argparse.Namespace(command_line=("model", "info"), model_command="info")
    assert handed_over(ns) == []


def test_torch_commands_without_a_training_env_say_how_to_make_one(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    monkeypatch.setenv("SEMMAP_TRAIN_PYTHON", str(tmp_path / "no-python"))
    monkeypatch.setattr("app.cli.model.TRAIN_VENV_PYTHON", tmp_path / "none")
    assert main(["model", "info"]) == 2
    err = capsys.readouterr().err
    assert "semmap: error:" in err and "torch==2.14.1" in err


def test_dataset_validate_exit_code_follows_the_problems_found(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    names = "\n".join(f"  {i}: {c}" for i, c in enumerate(CLASSES))
    (tmp_path / "data.yaml").write_text(f"path: {tmp_path}\ntrain: images/train\nval: images/val\nnames:\n{names}\n")
    for split in ("train", "val"):
        (tmp_path / "images" / split).mkdir(parents=True)
        (tmp_path / "labels" / split).mkdir(parents=True)
        (tmp_path / "images" / split / "x.jpg").write_bytes(b"\xff\xd8")
        (tmp_path / "labels" / split / "x.txt").write_text("1 0.1 0.1 0.4 0.1 0.4 0.6\n")
    assert main(["model", "dataset", "validate", str(tmp_path)]) == 0
    (tmp_path / "labels" / "val" / "x.txt").write_text("9 0.1 0.1 0.4 0.1 0.4 0.6\n")
    assert main(["model", "dataset", "validate", str(tmp_path)]) == 2
    assert "class id 9 out of range" in capsys.readouterr().out


def test_labelme_folder_converts_through_the_cli(tmp_path: Path) -> None:
    (tmp_path / "a.json").write_text(
        '{"imagePath": "a.png", "imageWidth": 10, "imageHeight": 10, '
        '"shapes": [{"label": "bench", "points": [[0, 0], [5, 0], [5, 5]]}]}'
    )
    assert main(["model", "dataset", "from-labelme", str(tmp_path), "--out", str(tmp_path / "labels")]) == 0
    assert (tmp_path / "labels" / "a.txt").read_text().startswith("2 0.000000 0.000000 0.500000")


def test_set_conf_stores_the_threshold_the_detector_then_uses(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import shutil

    from engine.detect.onnx_detector import OnnxDetector

    model = tmp_path / "m.onnx"
    shutil.copy(Path(__file__).parents[2] / "models" / "weights" / "msyolo-320-int8.onnx", model)
    before = OnnxDetector(model)
    assert main(["model", "set-conf", str(model), "0.45", "--note", "sweep on seeds 6,7"]) == 0
    after = OnnxDetector(model)
    assert after.conf == 0.45 and after.info.metadata["semmap_conf_note"] == "sweep on seeds 6,7"
    assert after.class_names == before.class_names and after.input_size == before.input_size
    assert "threshold 0.45" in capsys.readouterr().out
    saved = model.read_bytes()
    assert main(["model", "set-conf", str(model), "1.5"]) == 2
    assert "in [0, 1]" in capsys.readouterr().err
    assert model.read_bytes() == saved  # a refused call leaves the file as it was
    assert main(["model", "set-conf", str(tmp_path / "missing.onnx"), "0.3"]) == 2
    assert main(["model", "set-conf", str(model), "door=0.3,bench=0.6,default=0.4"]) == 0
    per = OnnxDetector(model)
    assert (per.conf, per.class_conf) == (0.4, {"door": 0.3, "bench": 0.6})
    assert per.threshold("door") == 0.3 and per.threshold("fire_hydrant") == 0.4
    assert main(["model", "set-conf", str(model), "sofa=0.3"]) == 2
    assert "CLASS=SCORE" in capsys.readouterr().err


def test_bench_times_the_shipped_model_in_each_mode_and_refuses_a_bad_period(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import json

    weights = Path(__file__).parents[2] / "models" / "weights"
    ms_, base_ = "msyolo-320-int8", "yolov8n-seg-320-fp32"  # a yolov8n-seg-*-fp32 name is its size's baseline
    models = ["--models", f"{ms_}={weights / 'msyolo-320-int8.onnx'}", f"{base_}={weights / 'yolov8n-seg-320.onnx'}"]
    runs = {}
    for mode, extra in {"default": [], "spin": ["--spin"], "paced": ["--spin", "--period-ms", "40"]}.items():
        out = tmp_path / f"{mode}.json"
        assert main(["model", "bench", *models, "--rounds", "3", "--json", str(out), *extra]) == 0
        runs[mode] = json.loads(out.read_text())
    assert [(r["spin"], r["period_ms"], r["interleaved"]) for r in runs.values()] == [
        (False, 0.0, True), (True, 0.0, False), (True, 40.0, False)
    ]
    for r in runs.values():
        ms, base = r["models"][ms_], r["models"][base_]
        assert ms["precision"] == "int8-qdq" and base["precision"] == "fp32" and ms["imgsz"] == 320
        assert 0 < ms["median_ms"] <= ms["p95_ms"] and ms["e2e_median_ms"] > 0
        assert base["ratio_to_baseline"] == 1.0 and ms["ratio_to_baseline"] == ms["median_ms"] / base["median_ms"]
        # the threading mode changes the time, never what the model finds on the frame
        assert ms["detections_on_frame"] == runs["default"]["models"][ms_]["detections_on_frame"] > 0
    assert main(["model", "bench", *models, "--period-ms", "-5"]) == 2
    assert "--period-ms" in capsys.readouterr().err
    # any other name is just a name: timed, with no ratio (this one used to crash the name parsing)
    other = ["--models", f"yolov8n-seg-fp32={weights / 'yolov8n-seg-320.onnx'}"]
    assert main(["model", "bench", *other, "--rounds", "2", "--json", str(tmp_path / "o.json")]) == 0
    named = json.loads((tmp_path / "o.json").read_text())["models"]["yolov8n-seg-fp32"]
    assert named["median_ms"] > 0 and "ratio_to_baseline" not in named
    # a shipped file given by path is named by its stem, and yolov8n-seg-320 is 320's baseline
    bare = ["--models", str(weights / "yolov8n-seg-320.onnx"), f"ms={weights / 'msyolo-320-int8.onnx'}"]
    assert main(["model", "bench", *bare, "--rounds", "2", "--json", str(tmp_path / "b.json")]) == 0
    got = json.loads((tmp_path / "b.json").read_text())["models"]
    assert got["yolov8n-seg-320"]["ratio_to_baseline"] == 1.0
    assert got["ms"]["ratio_to_baseline"] == got["ms"]["median_ms"] / got["yolov8n-seg-320"]["median_ms"]


def test_bench_slices_times_each_model_sliced_beside_it_and_refuses_a_bad_spec(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import json

    weights = Path(__file__).parents[2] / "models" / "weights"
    models = ["--models", f"ms={weights / 'msyolo-320-int8.onnx'}"]
    out = tmp_path / "s.json"
    assert main(["model", "bench", *models, "--slices", "2x0.6", "--rounds", "3", "--json", str(out)]) == 0
    got = json.loads(out.read_text())["models"]
    assert list(got) == ["ms", "ms+2x0.6"]
    one, sliced = got["ms"], got["ms+2x0.6"]
    assert (one["slicing"], sliced["slicing"]) == (None, "2x0.6")
    # five detector passes per frame: the whole detector takes longer than one pass's network and whole call
    assert sliced["e2e_median_ms"] > 2 * one["e2e_median_ms"]
    assert sliced["detections_on_frame"] >= one["detections_on_frame"]
    assert main(["model", "bench", *models, "--slices", "2by0.6"]) == 2
    assert "GRIDxTILE" in capsys.readouterr().err


def test_set_confirm_stores_rules_that_the_detector_reads_and_can_remove_them(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import shutil

    from engine.detect.onnx_detector import OnnxDetector

    model = tmp_path / "m.onnx"
    shutil.copy(Path(__file__).parents[2] / "models" / "weights" / "msyolo-320-int8.onnx", model)
    conf = OnnxDetector(model).class_conf
    assert main(["model", "set-confirm", str(model), "door=5/8, fire_hydrant=4/6", "--note", "seeds 6,7"]) == 0
    tuned = OnnxDetector(model)
    assert tuned.class_confirm == {"door": (5, 8), "fire_hydrant": (4, 6)} and tuned.class_conf == conf
    assert tuned.info.metadata["semmap_confirm_note"] == "seeds 6,7"
    assert "door 5/8, fire_hydrant 4/6" in capsys.readouterr().out
    saved = model.read_bytes()
    for bad, match in [("sofa=5/8", "CLASS=N/M"), ("door=8/5", "1 <= N <= M"), ("door=five", "N/M"), (",", "none")]:
        assert main(["model", "set-confirm", str(model), bad]) == 2
        assert match in capsys.readouterr().err
    assert model.read_bytes() == saved  # refused calls leave the file as it was
    assert main(["model", "set-confirm", str(model), "none"]) == 0
    plain = OnnxDetector(model)
    assert plain.class_confirm == {} and "semmap_confirm_note" not in plain.info.metadata


def test_set_confirm_repairs_broken_rules_and_never_leaves_a_half_written_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import shutil

    import onnx

    from engine.detect.onnx_detector import OnnxDetector
    from engine.errors import ModelError

    model = tmp_path / "m.onnx"
    shutil.copy(Path(__file__).parents[2] / "models" / "weights" / "msyolo-320-int8.onnx", model)
    m = onnx.load(str(model))
    for p in m.metadata_props:
        if p.key == "semmap_confirm":
            p.value = '{"door": "eight of ten"}'
    onnx.save(m, str(model))
    with pytest.raises(ModelError, match="semmap_confirm door"):
        OnnxDetector(model)
    assert main(["model", "set-confirm", str(model), "door=3/4"]) == 0
    fixed = OnnxDetector(model)
    assert fixed.class_confirm == {"door": (3, 4)}
    assert "semmap_confirm_note" not in fixed.info.metadata  # the old note described other rules
    assert main(["model", "set-confirm", str(model), "door=3/4,door=5/8"]) == 2
    assert "each class once" in capsys.readouterr().err
    assert main(["model", "set-confirm", str(model), "none", "--note", "why"]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.onnx"]  # no temporary files left


def _small_dataset(root: Path, sizes: dict[str, tuple[int, int]]) -> Path:
    """A valid dataset: one image per split, of the given (width, height), with a label, plus one without."""
    root.mkdir(parents=True)
    names = "\n".join(f"  {i}: {c}" for i, c in enumerate(CLASSES))
    (root / "data.yaml").write_text(f"path: {root}\ntrain: images/train\nval: images/val\nnames:\n{names}\n")
    rng = np.random.default_rng(0)
    for split, (w, h) in sizes.items():
        (root / "images" / split).mkdir(parents=True)
        (root / "labels" / split).mkdir(parents=True)
        img = (rng.random((h, w, 3)) * 255).astype(np.uint8)
        cv2.imwrite(str(root / "images" / split / "a.png"), img)
        cv2.imwrite(str(root / "images" / split / "empty.jpg"), img)
        (root / "labels" / split / "a.txt").write_text("1 0.1 0.1 0.4 0.1 0.4 0.6\n0 0.5 0.5 0.9 0.5 0.9 0.9\n")
    return root


def test_dataset_pack_shrinks_images_keeps_labels_and_resolves_where_it_is_moved(tmp_path: Path) -> None:
    src = _small_dataset(tmp_path / "src", {"train": (640, 480), "val": (200, 100)})
    out = tmp_path / "packed"
    assert main(["model", "dataset", "pack", str(src), "--out", str(out), "--imgsz", "320", "--quality", "90"]) == 0
    assert cv2.imread(str(out / "images" / "train" / "a.jpg")).shape == (240, 320, 3)  # long side 320
    assert cv2.imread(str(out / "images" / "val" / "a.jpg")).shape == (100, 200, 3)  # never enlarged
    assert (out / "images" / "train" / "empty.jpg").exists() and not (out / "labels" / "train" / "empty.txt").exists()
    for split in ("train", "val"):
        assert (out / "labels" / split / "a.txt").read_bytes() == (src / "labels" / split / "a.txt").read_bytes()
    data = yaml.safe_load((out / "data.yaml").read_text())
    assert "path" not in data and data["names"] == dict(enumerate(CLASSES))
    moved = tmp_path / "elsewhere"
    out.rename(moved)
    report = validate_dataset(moved)
    assert report.ok and report.images == {"train": 2, "val": 2} and report.instances["door"] == 2


def test_dataset_pack_refuses_a_bad_dataset_and_an_occupied_out(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src = _small_dataset(tmp_path / "src", {"train": (64, 48), "val": (64, 48)})
    assert main(["model", "dataset", "pack", str(src), "--out", str(tmp_path / "a")]) == 0
    assert main(["model", "dataset", "pack", str(src), "--out", str(tmp_path / "a")]) == 2
    assert "exists and is not empty" in capsys.readouterr().err
    (src / "labels" / "val" / "a.txt").write_text("7 0.1 0.1 0.4 0.1 0.4 0.6\n")
    assert main(["model", "dataset", "pack", str(src), "--out", str(tmp_path / "b")]) == 2
    assert "class id 7 out of range" in capsys.readouterr().err and not (tmp_path / "b").exists()


def test_two_images_of_one_name_are_a_dataset_problem(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = _small_dataset(tmp_path / "src", {"train": (64, 48), "val": (64, 48)})
    assert validate_dataset(src).ok
    cv2.imwrite(str(src / "images" / "train" / "a.jpg"), np.zeros((48, 64, 3), np.uint8))  # beside a.png
    report = validate_dataset(src)
    assert [e for e in report.errors if e.endswith("a.png: same name as a.jpg: both would read a.txt")]
    assert main(["model", "dataset", "pack", str(src), "--out", str(tmp_path / "p")]) == 2


def _winning(report: dict, name: str, cls: str) -> dict:  # type: ignore[type-arg]
    """``report`` with one more sweep variant, ``name``, that scores a perfect F1 on ``cls``."""
    row = {**report["semmap"], "per_class": {**report["semmap"]["per_class"], cls: {"f1": 1.0, "precision": 1.0,
                                                                                      "gt_objects": 1}}}
    return {**report, name: row}


def test_apply_sweep_stores_each_classes_best_setting_in_every_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import json
    import shutil

    from engine.detect.onnx_detector import OnnxDetector
    from engine.eval.tuning import variant_settings

    weights = Path(__file__).parents[2] / "models" / "weights"
    models = [tmp_path / "a.onnx", tmp_path / "b.onnx"]
    shutil.copy(weights / "msyolo-320-int8.onnx", models[0])
    shutil.copy(weights / "msyolo-320.onnx", models[1])
    before = OnnxDetector(models[0])
    sweep = tmp_path / "sweep.json"
    assert main([
        "eval", "--seeds", "6", "--frames", "200", "--workers", "1", "--method", "semmap", "--quiet",
        "--detector", str(models[0]), "--sweep-conf", "0.3,0.7", "--sweep-confirm", "3/5,1/1", "--json", str(sweep),
    ]) == 0  # fmt: skip
    report = json.loads(sweep.read_text())
    best = report["_sweep_best_per_class"]
    assert best and set(best) <= set(CLASSES)
    # apply-sweep recomputes each class's best from the variants' scores: a stale stored choice is ignored
    sweep.write_text(json.dumps({**report, "_sweep_best_per_class": {c: "semmap@c0.9" for c in best}}))
    capsys.readouterr()
    assert main(["model", "apply-sweep", str(sweep), *map(str, models)]) == 0
    out = capsys.readouterr().out
    for m in models:
        det = OnnxDetector(m)
        for cls in CLASSES:
            if cls in best:
                v = variant_settings(best[cls])
                assert det.threshold(cls) == v["conf"] and "/".join(map(str, det.class_confirm[cls])) == v["confirm"]
            else:  # a class the buildings did not hold keeps what it had
                assert det.threshold(cls) == before.threshold(cls)
        assert det.conf == before.conf and "buildings 6" in det.info.metadata["semmap_conf_note"]
        assert str(m) in out
    # Refusals leave every file as it was: no sweep in the report, a gate (no model can store it), a bad file.
    saved = [m.read_bytes() for m in models]
    plain = tmp_path / "plain.json"
    plain.write_text(json.dumps({"semmap": report["semmap"]}))
    gated = tmp_path / "gated.json"
    gated.write_text(json.dumps(_winning(report, "semmap@c0.3/g0.5", "door")))
    dmin = tmp_path / "dmin.json"
    dmin.write_text(json.dumps(_winning(report, "semmap@c0.3/dmin0.5", "door")))
    bmin = tmp_path / "bmin.json"
    bmin.write_text(json.dumps(_winning(report, "semmap@c0.3/bmin0.8", "bench")))
    placed = tmp_path / "placed.json"
    placed.write_text(json.dumps(_winning(report, "semmap@c0.3/nodoorways", "door")))
    policy = tmp_path / "policy.json"
    policy.write_text(json.dumps(_winning(report, "semmap@c0.3/door.max_length_m=2", "door")))
    oracle = tmp_path / "oracle.json"
    oracle.write_text(json.dumps({**report, "_run": {**report["_run"], "detector": "oracle"}}))
    presets = tmp_path / "presets.json"
    presets.write_text(json.dumps({"default": report, "harsh": report}))
    for args, message in [
        ([str(oracle), str(models[0])], "oracle"),
        ([str(presets), str(models[0])], "several --noise presets"),
        ([str(plain), str(models[0])], "no sweep"),
        ([str(gated), str(models[0])], "association gate"),
        ([str(dmin), str(models[0])], "minimum length"),
        ([str(bmin), str(models[0])], "benches' minimum length"),
        ([str(placed), str(models[0])], "placement at doorways"),
        ([str(policy), str(models[0])], "registrar policy field"),
        ([str(sweep), str(models[0]), str(tmp_path / "missing.onnx")], "missing.onnx"),
        ([str(tmp_path / "none.json"), str(models[0])], "not a readable JSON report"),
    ]:
        assert main(["model", "apply-sweep", *args]) == 2
        assert message in capsys.readouterr().err
    assert [m.read_bytes() for m in models] == saved
    assert variant_settings("semmap@default") == {
        "conf": None, "confirm": None, "gate_m": None, "door_min_m": None, "bench_min_m": None, "doorways": None,
        "miss_view_cos": None, "weak_conf": None, "policy": ()}  # fmt: skip
    assert variant_settings("semmap@c0.4/5of8/g0.5/dmin0.6/bmin0.8/nodoorways/mv-1/w0.2") == {
        "conf": 0.4, "confirm": "5/8", "gate_m": 0.5, "door_min_m": 0.6, "bench_min_m": 0.8, "doorways": False,
        "miss_view_cos": -1.0, "weak_conf": 0.2, "policy": ()}
    assert variant_settings("semmap@doorways")["doorways"] is True
    with pytest.raises(Exception, match="not a semmap sweep variant"):
        variant_settings("semmap@x0.3")

    # A variant that left the threshold or the rule alone ran with the sweep's own: that is what is stored.
    own = tmp_path / "own.json"
    run = {**report["_run"], "class_conf": {"door": 0.42}, "conf": 0.3, "confirm": None, "class_confirm": {}}
    own.write_text(json.dumps(_winning(_winning({**report, "_run": run}, "semmap@1of1", "door"), "semmap@c0.5",
                                       "bench")))  # fmt: skip
    uniform = tmp_path / "uniform.json"
    run = {**report["_run"], "class_conf": {}, "conf": 0.35, "confirm": [4, 6], "class_confirm": {}}
    uniform.write_text(json.dumps(_winning(_winning({**report, "_run": run}, "semmap@5of8", "door"), "semmap@c0.5",
                                           "bench")))  # fmt: skip
    assert main(["model", "apply-sweep", str(own), str(models[0])]) == 0
    det = OnnxDetector(models[0])
    assert (det.threshold("door"), det.class_confirm["door"]) == (0.42, (1, 1))
    assert det.threshold("bench") == 0.5 and "bench" not in det.class_confirm  # the registrar's default, as swept
    assert main(["model", "apply-sweep", str(uniform), str(models[0])]) == 0
    det = OnnxDetector(models[0])
    assert (det.threshold("door"), det.class_confirm["door"]) == (0.35, (5, 8))
    assert (det.threshold("bench"), det.class_confirm["bench"]) == (0.5, (4, 6))


def test_warmup_is_short_from_trained_weights_and_can_be_set_either_way() -> None:
    from models.train import add_arguments, warmup_overrides

    assert warmup_overrides(init=True, warmup_epochs=None) == {"warmup_epochs": 1.0, "warmup_bias_lr": 0.0}
    assert warmup_overrides(init=True, warmup_epochs=0.2) == {"warmup_epochs": 0.2, "warmup_bias_lr": 0.0}
    assert warmup_overrides(init=False, warmup_epochs=None) == {}  # ultralytics' own 3 epochs, bias lr 0.1
    assert warmup_overrides(init=False, warmup_epochs=0.5) == {"warmup_epochs": 0.5}
    with pytest.raises(SystemExit, match="--warmup-epochs must be 0 or more"):
        warmup_overrides(init=True, warmup_epochs=-1.0)
    p = argparse.ArgumentParser()
    add_arguments(p)
    assert p.parse_args(["--data", "d", "--warmup-epochs", "0.2"]).warmup_epochs == 0.2
    assert p.parse_args(["--data", "d"]).warmup_epochs is None


def test_apply_sweep_select_smooth_stores_the_plateaus_inside(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import json
    import shutil

    from engine.detect.onnx_detector import OnnxDetector
    from engine.registration.config import WEAK_CONF

    model = tmp_path / "m.onnx"
    shutil.copy(Path(__file__).parents[2] / "models" / "weights" / "msyolo-320-int8.onnx", model)
    report: dict = {"_run": {"detector": str(model), "conf": 0.25, "seeds": [6, 7], "weak_conf": WEAK_CONF}}  # type: ignore[type-arg]
    for c, f1 in {0.5: 0.95, 0.6: 0.95, 0.7: 0.95, 0.8: 1.0, 0.9: 0.6}.items():
        report[f"semmap@c{c:g}/3of5"] = {"per_class": {"door": {"f1": f1, "precision": 1.0, "gt_objects": 9}}}
    sweep = tmp_path / "sweep.json"
    sweep.write_text(json.dumps(report))
    assert main(["model", "apply-sweep", str(sweep), str(model)]) == 0
    assert OnnxDetector(model).threshold("door") == 0.8
    assert main(["model", "apply-sweep", str(sweep), str(model), "--select", "smooth"]) == 0
    det = OnnxDetector(model)
    assert det.threshold("door") == 0.7 and det.class_confirm["door"] == (3, 5)
    assert "neighbouring thresholds" in det.info.metadata["semmap_conf_note"]
    assert "(smooth)" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["model", "apply-sweep", str(sweep), str(model), "--select", "median"])
