"""The ONNX detector: decode, NMS, mask cropping, metadata, bad model files (tiny hand-built ONNX graphs)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from engine.detect.onnx_detector import (
    Letterbox,
    OnnxDetector,
    decode,
    letterbox,
    masks_from_prototypes,
    nms_class_aware,
)
from engine.errors import InputError, ModelError

onnx = pytest.importorskip("onnx")
from onnx import TensorProto, helper, numpy_helper  # noqa: E402

S = 32  # model input side
NAMES = ["door", "bench"]


def _head_output() -> np.ndarray:
    """(1, 4 + 2 classes + 2 masks, 5 anchors), hand-written."""
    anchors = [
        # cx, cy, w, h, door, bench, coef0, coef1
        [8, 8, 8, 8, 0.9, 0.0, 1, 0],  # kept: best door
        [9, 8, 8, 8, 0.8, 0.0, 1, 0],  # IoU 56/72 = 0.78 with the first door: suppressed
        [9, 8, 8, 8, 0.0, 0.7, 0, 1],  # same box, other class: kept (class-aware NMS)
        [16, 24, 8, 8, 0.6, 0.0, 1, 0],  # door straddling the prototype's +/- edge at x = 16
        [24, 24, 4, 4, 0.1, 0.05, 1, 1],  # below the score threshold
    ]
    return np.asarray(anchors, np.float32).T[None]


def _prototypes() -> np.ndarray:
    """(1, 2, 8, 8): prototype 0 is +1 on the left half of the input and -1 on the right; prototype 1 is +1."""
    p = np.ones((1, 2, S // 4, S // 4), np.float32)
    p[0, 0, :, S // 8 :] = -1
    return p


def _model(
    path: Path,
    metadata: dict[str, str] | None = None,
    outputs: int = 2,
    head: np.ndarray | None = None,
    protos: np.ndarray | None = None,
) -> Path:
    """An ONNX graph with the YOLOv8-seg interface whose outputs are constants (+ 0 * mean(input)): by default
    the ones above."""
    head = _head_output() if head is None else head
    protos = _prototypes() if protos is None else protos
    zero = helper.make_tensor("zero", TensorProto.FLOAT, [], [0.0])
    nodes = [
        helper.make_node("ReduceMean", ["images"], ["mean"], keepdims=0),
        helper.make_node("Mul", ["mean", "zero"], ["nothing"]),
        helper.make_node("Add", ["head", "nothing"], ["output0"]),
        helper.make_node("Add", ["protos", "nothing"], ["output1"]),
    ]
    outs = [
        helper.make_tensor_value_info("output0", TensorProto.FLOAT, list(head.shape)),
        helper.make_tensor_value_info("output1", TensorProto.FLOAT, list(protos.shape)),
    ][:outputs]
    graph = helper.make_graph(
        nodes,
        "tiny_yolo_seg",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, S, S])],
        outs,
        initializer=[
            zero,
            numpy_helper.from_array(head.astype(np.float32), "head"),
            numpy_helper.from_array(protos.astype(np.float32), "protos"),
        ],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    meta = {"names": "{0: 'door', 1: 'bench'}", "imgsz": f"[{S}, {S}]"} if metadata is None else metadata
    for k, v in meta.items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))
    onnx.save(model, str(path))
    return path


def test_decode_keeps_best_box_per_class_and_drops_low_scores() -> None:
    raw = decode(_head_output(), nc=2, conf=0.25, iou=0.7)
    assert raw.scores.tolist() == pytest.approx([0.9, 0.7, 0.6])
    assert raw.class_ids.tolist() == [0, 1, 0]
    np.testing.assert_allclose(raw.xyxy, [[4, 4, 12, 12], [5, 4, 13, 12], [12, 20, 20, 28]])
    np.testing.assert_allclose(raw.coefficients, [[1, 0], [0, 1], [1, 0]])


def test_nms_suppresses_overlaps_within_a_class_only() -> None:
    boxes = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [1, 0, 11, 10], [20, 20, 30, 30]], np.float32)
    scores = np.array([0.5, 0.9, 0.8, 0.3], np.float32)
    classes = np.array([0, 0, 1, 0], np.intp)
    assert nms_class_aware(boxes, scores, classes, iou=0.5).tolist() == [1, 2, 3]
    # with a looser threshold nothing overlaps enough (IoU of the two class-0 boxes is 90/110 = 0.82)
    assert nms_class_aware(boxes, scores, classes, iou=0.9).tolist() == [1, 2, 0, 3]


def test_mask_is_the_prototype_cut_to_its_box() -> None:
    lb = Letterbox(scale=1.0, pad_x=0, pad_y=0, width=S, height=S)
    coef = np.array([[1, 0], [0, 1]], np.float32)
    boxes = np.array([[12, 20, 20, 28], [5, 4, 13, 12]], np.float32)
    masks = masks_from_prototypes(coef, _prototypes()[0], boxes, lb, S)
    want0 = np.zeros((S, S), bool)
    want0[20:28, 12:16] = True  # the box, left of the prototype's sign change at x = 16
    want1 = np.zeros((S, S), bool)
    want1[4:12, 5:13] = True  # prototype 1 is positive everywhere: the whole box
    np.testing.assert_array_equal(masks[0], want0)
    np.testing.assert_array_equal(masks[1], want1)


def _ramps() -> np.ndarray:
    """(2, 8, 8): prototype 0 falls from left to right (4 - column), prototype 1 rises (column - 2); both are
    positive on columns 3, their logits equal at column 3."""
    col = np.arange(S // 4, dtype=np.float32)[None, :].repeat(S // 4, 0)
    return np.stack([4 - col, col - 2])


def test_same_class_masks_share_no_pixel_each_goes_to_the_higher_logit() -> None:
    lb = Letterbox(scale=1.0, pad_x=0, pad_y=0, width=S, height=S)
    coef = np.eye(2, dtype=np.float32)
    boxes = np.array([[0, 0, S, S], [0, 0, S, S]], np.float32)
    both = masks_from_prototypes(coef, _ramps(), boxes, lb, S)
    shared = both[0] & both[1]
    assert shared.sum() > 0  # ultralytics' masks overlap on the middle columns
    one = masks_from_prototypes(coef, _ramps(), boxes, lb, S, class_ids=np.array([0, 0]))
    assert not (one[0] & one[1]).any()
    np.testing.assert_array_equal(one[0] | one[1], both[0] | both[1])  # no pixel is lost, only given to one
    # the logits on the frame's pixel centres: column x samples the prototype at (x + 0.5) / 4 - 0.5
    x = (np.arange(S) + 0.5) / 4 - 0.5
    first_wins = np.broadcast_to((4 - x) >= (x - 2), (S, S))
    np.testing.assert_array_equal(one[0][shared], first_wins[shared])
    np.testing.assert_array_equal(one[1][shared], ~first_wins[shared])
    assert one[0][shared].any() and one[1][shared].any()
    # other classes keep their overlap (a door and a bench may stand where one another's boxes are)
    two = masks_from_prototypes(coef, _ramps(), boxes, lb, S, class_ids=np.array([0, 1]))
    np.testing.assert_array_equal(two, both)


def test_a_pixel_outside_a_box_is_never_lost_to_it() -> None:
    lb = Letterbox(scale=1.0, pad_x=0, pad_y=0, width=S, height=S)
    coef = np.array([[1, 0], [0, 1]], np.float32)
    # detection 1 (prototype 1: +1 everywhere, higher than detection 0's ramp on the right) is boxed to the
    # bottom half; detection 0 keeps its top half whole
    boxes = np.array([[0, 0, S, S], [0, 16, S, S]], np.float32)
    protos = np.stack([_ramps()[0] + 2, np.full((S // 4, S // 4), 3, np.float32)])
    both = masks_from_prototypes(coef, protos, boxes, lb, S)
    one = masks_from_prototypes(coef, protos, boxes, lb, S, class_ids=np.array([1, 1]))
    np.testing.assert_array_equal(one[0][:16], both[0][:16])
    assert both[0][16:].sum() > one[0][16:].sum() > 0  # below, detection 1 takes where its logit is higher
    assert not (one[0] & one[1]).any()


def test_exclusive_masks_do_not_depend_on_the_callers_threshold(tmp_path: Path) -> None:
    # three bins over one another's boxes (IoU 0.6 at most: NMS keeps all): 0.9 on the falling ramp, 0.3 on
    # the rising one, 0.2 (below EXCLUSIVE_MIN_SCORE) on the rising one too
    anchors = [
        [16, 16, 32, 32, 0.9, 0.0, 1, 0],
        [22, 16, 20, 32, 0.3, 0.0, 0, 1],
        [26, 16, 12, 32, 0.2, 0.0, 0, 1],
    ]
    head = np.asarray(anchors, np.float32).T[None]
    names = {"names": "{0: 'rubbish_bin', 1: 'bench'}", "imgsz": f"[{S}, {S}]"}  # bins: compact, exclusive
    path = _model(tmp_path / "ramps.onnx", names, head=head, protos=_ramps()[None])
    frame = np.zeros((S, S, 3), np.uint8)
    alone = OnnxDetector(path, conf=0.5)(frame)
    assert alone.class_names == ("rubbish_bin",)
    all3 = OnnxDetector(path, conf=0.1)(frame)
    assert all3.scores.tolist() == pytest.approx([0.9, 0.3, 0.2])
    # the 0.9 bin's mask is the same whether the 0.3 bin was asked for or not: it lost the right-hand
    # columns to it either way
    np.testing.assert_array_equal(alone.masks[0], all3.masks[0])
    raw = OnnxDetector(path, conf=0.5, exclusive_masks=False)(frame)
    assert raw.masks[0].sum() > alone.masks[0].sum() > 0
    assert not (all3.masks[0] & all3.masks[1]).any()
    # the 0.2 bin takes nothing and keeps its own mask whole
    raw3 = OnnxDetector(path, conf=0.1, exclusive_masks=False)(frame)
    np.testing.assert_array_equal(all3.masks[2], raw3.masks[2])
    assert (all3.masks[2] & all3.masks[1]).any()


def test_doors_and_benches_keep_overlapping_masks(tmp_path: Path) -> None:
    """Long objects are detected in pieces beside the whole: only bins share their pixels out."""
    anchors = [[16, 16, 32, 32, 0.9, 0.0, 1, 0], [22, 16, 20, 32, 0.8, 0.0, 0, 1]]
    head = np.asarray(anchors, np.float32).T[None]
    path = _model(tmp_path / "doors.onnx", head=head, protos=_ramps()[None])  # door, bench
    det = OnnxDetector(path, conf=0.25)
    assert det.exclusive_classes == ()
    out = det(np.zeros((S, S, 3), np.uint8))
    assert out.class_names == ("door", "door") and (out.masks[0] & out.masks[1]).any()


def test_letterbox_matches_ultralytics_arithmetic() -> None:
    img = np.zeros((480, 640, 3), np.uint8)
    boxed, lb = letterbox(img, 320)
    assert boxed.shape == (320, 320, 3)
    assert (lb.scale, lb.pad_x, lb.pad_y) == (0.5, 0, 40)
    assert boxed[0, 0].tolist() == [114, 114, 114] and boxed[40, 0].tolist() == [0, 0, 0]


def test_tiny_model_end_to_end_on_a_letterboxed_frame(tmp_path: Path) -> None:
    det = OnnxDetector(_model(tmp_path / "tiny.onnx"), threads=1)
    assert det.class_names == ("door", "bench") and det.input_size == S and det.info.num_masks == 2
    # a 64 x 32 frame: scale 0.5 into the 32 x 32 input, 8 grey rows above and below
    out = det(np.zeros((32, 64, 3), np.uint8))
    assert out.class_names == ("door", "bench", "door")
    np.testing.assert_allclose(out.scores, [0.9, 0.7, 0.6], rtol=1e-6)
    # input boxes minus the padding, divided by the scale; the third is clipped to the frame's bottom
    np.testing.assert_allclose(out.xyxy, [[8, 0, 24, 8], [10, 0, 26, 8], [24, 24, 40, 32]])
    assert out.masks.shape == (3, 32, 64)
    want = np.zeros((32, 64), bool)
    want[24:32, 24:32] = True  # input x < 16 is frame x < 32
    np.testing.assert_array_equal(out.masks[2], want)


def test_metadata_round_trip_with_semmap_keys(tmp_path: Path) -> None:
    meta = {"semmap_classes": '["fire_extinguisher", "evacuation_box"]', "semmap_imgsz": str(S)}
    det = OnnxDetector(_model(tmp_path / "m.onnx", meta))
    assert det.class_names == ("fire_extinguisher", "evacuation_box")
    assert det.info.metadata["semmap_imgsz"] == str(S)


def test_missing_or_corrupt_model_file_is_a_model_error(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="does not exist"):
        OnnxDetector(tmp_path / "nope.onnx")
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"this is not a protobuf" * 10)
    with pytest.raises(ModelError, match="not a loadable ONNX model"):
        OnnxDetector(bad)


def test_wrong_model_shape_or_metadata_is_a_model_error(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="1 input, 2 outputs"):
        OnnxDetector(_model(tmp_path / "one.onnx", outputs=1))
    with pytest.raises(ModelError, match="unknown class"):
        OnnxDetector(_model(tmp_path / "cls.onnx", {"names": "{0: 'cat', 1: 'dog'}"}))
    with pytest.raises(ModelError, match="no class names"):
        OnnxDetector(_model(tmp_path / "none.onnx", {}))
    with pytest.raises(ModelError, match="do not fit 3 classes"):
        OnnxDetector(_model(tmp_path / "n3.onnx", {"names": "['door', 'bench', 'door_1']"}))


def test_model_spec_resolves_to_a_file_or_a_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from engine.detect.onnx_detector import resolve_model_path

    m = _model(tmp_path / "tiny.onnx")
    assert resolve_model_path(str(m)) == m
    monkeypatch.setenv("SEMMAP_DETECTOR_MODEL", str(m))
    assert resolve_model_path("model") == m
    with pytest.raises(InputError, match="expected 'oracle', 'model' or a path"):
        resolve_model_path("yolo")
    with pytest.raises(ModelError, match="does not exist"):
        resolve_model_path(str(tmp_path / "gone.onnx"))


def test_eval_harness_runs_an_onnx_detector_on_rendered_colour(tmp_path: Path) -> None:
    from engine.eval.harness import EvalConfig, run_building

    cfg = EvalConfig(seeds=(1,), methods=("naive",), detector=str(_model(tmp_path / "tiny.onnx")), max_frames=4,
                     workers=1)
    out = run_building(1, cfg)
    assert out["frames"] == 4
    # the tiny model reports the same three instances in every frame
    assert out["methods"]["naive"]["overall"]["raw_detections"] == 4 * 3


def test_score_threshold_comes_from_the_argument_then_the_tuned_metadata_then_the_default(tmp_path: Path) -> None:
    base = {"names": "{0: 'door', 1: 'bench'}", "imgsz": f"[{S}, {S}]"}
    plain = _model(tmp_path / "plain.onnx")
    tuned = _model(tmp_path / "tuned.onnx", {**base, "semmap_conf": "0.65"})
    assert OnnxDetector(plain).conf == 0.25
    assert OnnxDetector(tuned).conf == 0.65
    assert OnnxDetector(tuned, conf=0.05).conf == 0.05
    # The tuned threshold drops the 0.6 door the default keeps.
    assert OnnxDetector(tuned)(np.zeros((32, 64, 3), np.uint8)).class_names == ("door", "bench")
    with pytest.raises(ModelError, match="semmap_conf"):
        OnnxDetector(_model(tmp_path / "bad.onnx", {**base, "semmap_conf": "high"}))


def test_per_class_thresholds_from_metadata_in_the_detector_and_in_the_eval_harness(tmp_path: Path) -> None:
    from engine.eval.harness import EvalConfig, Variant, run_building

    base = {"names": "{0: 'door', 1: 'bench'}", "imgsz": f"[{S}, {S}]"}
    path = _model(tmp_path / "per.onnx", {**base, "semmap_conf": '{"door": 0.85, "default": 0.3}'})
    det = OnnxDetector(path)
    assert (det.conf, det.class_conf) == (0.3, {"door": 0.85})
    out = det(np.zeros((32, 64, 3), np.uint8))
    assert out.class_names == ("door", "bench")  # the 0.6 door is under door's 0.85; the 0.7 bench passes 0.3
    everything = OnnxDetector(path, conf=0.0)(np.zeros((32, 64, 3), np.uint8))
    assert len(everything) == 4 and det.keep(everything).class_names == ("door", "bench")
    low_door = OnnxDetector(_model(tmp_path / "low.onnx", {**base, "semmap_conf": '{"door": 0.05, "default": 0.8}'}))
    got = low_door(np.zeros((32, 64, 3), np.uint8))
    assert got.class_names == ("door", "door", "door")  # 0.9, 0.6 and the 0.1 door; the 0.7 bench is under 0.8
    np.testing.assert_allclose(got.scores, [0.9, 0.6, 0.1], rtol=1e-6)
    with pytest.raises(ModelError, match="names 'sofa'"):
        OnnxDetector(_model(tmp_path / "sofa.onnx", {**base, "semmap_conf": '{"sofa": 0.5}'}))
    # The harness feeds the base method the model's own thresholds and a variant its global one.
    cfg = EvalConfig(seeds=(1,), methods=("naive",), detector=str(path), max_frames=3, workers=1,
                     variants=(Variant(conf=0.5), Variant(conf=0.05)))
    r = run_building(1, cfg)
    assert r["methods"]["naive"]["overall"]["raw_detections"] == 3 * 2
    assert r["methods"]["semmap@c0.5"]["overall"]["raw_detections"] == 3 * 3
    assert r["methods"]["semmap@c0.05"]["overall"]["raw_detections"] == 3 * 4  # the detector ran at the lowest
    assert r["class_conf"] == {"door": 0.85}


def test_tuned_confirmation_rules_from_metadata_reach_semmap_in_the_eval_harness(tmp_path: Path) -> None:
    from engine.eval.harness import EvalConfig, Variant, run_building
    from engine.registration.config import DEFAULT_POLICIES, RegistrarConfig, per_class_confirm

    base = {"names": "{0: 'door', 1: 'bench'}", "imgsz": f"[{S}, {S}]"}
    assert OnnxDetector(_model(tmp_path / "plain.onnx")).class_confirm == {}
    strict = _model(tmp_path / "strict.onnx", {**base, "semmap_confirm": '{"door": "9/9", "bench": "9/9"}'})
    loose = _model(tmp_path / "loose.onnx", {**base, "semmap_confirm": '{"door": "1/1", "bench": "1/1"}'})
    assert OnnxDetector(strict).class_confirm == {"door": (9, 9), "bench": (9, 9)}
    for bad, match in [('{"sofa": "5/8"}', "names 'sofa'"), ('{"door": "9/8"}', "1 <= N <= M"),
                       ('"5/8"', "not an object"), ('{"door": 5}', "expected a rule N/M")]:
        with pytest.raises(ModelError, match=match):
            OnnxDetector(_model(tmp_path / "bad.onnx", {**base, "semmap_confirm": bad}))
    cfg = per_class_confirm({"door": (5, 8)})
    assert cfg is not None and (cfg.policy("door").confirm_hits, cfg.policy("door").confirm_window) == (5, 8)
    assert cfg.policy("bench") == DEFAULT_POLICIES["bench"] and per_class_confirm({}) is None
    assert per_class_confirm({}, RegistrarConfig()) == RegistrarConfig()
    # The same detections every frame: 9 of 9 confirms nothing in 6 frames, 1 of 1 confirms at once; --confirm (here a
    # variant's rule) replaces the model's rules for every class. The dummy model's masks are anywhere in the image
    # and the robot moves less than RegistrarConfig.min_baseline_m in 6 frames: the 3D rules are off here.
    any_shape = (("", "min_baseline_m", 0.0), ("all", "max_bottom_m", 0.0), ("all", "min_top_m", 0.0))
    own, rule = Variant(policy=any_shape), Variant(confirm=(2, 3), policy=any_shape)
    got = {}
    for name, path in [("strict", strict), ("loose", loose)]:
        cfg6 = EvalConfig(seeds=(1,), methods=("semmap",), detector=str(path), max_frames=6, workers=1, conf=0.5,
                          variants=(own, rule))
        r = run_building(1, cfg6)
        got[name] = {k: v["overall"]["landmarks"] for k, v in r["methods"].items()}
        assert r["class_confirm"] == {c: f"{n}/{m}" for c, (n, m) in OnnxDetector(path).class_confirm.items()}
    assert got["strict"][own.name] == 0 < got["loose"][own.name]
    assert got["strict"][rule.name] == got["loose"][rule.name]


def test_detect_split_gives_the_thresholded_detections_and_the_weak_ones_apart(tmp_path: Path) -> None:
    """Door threshold 0.85, others 0.3 (anchors, best class each: doors 0.9, 0.8 suppressed by the 0.9 one, 0.6 and
    0.1; bench 0.7): the call's thresholds keep the 0.9 door and the 0.7 bench; from a 0.05 floor the other doors
    are weak."""
    base = {"names": "{0: 'door', 1: 'bench'}", "imgsz": f"[{S}, {S}]"}
    det = OnnxDetector(_model(tmp_path / "per.onnx", {**base, "semmap_conf": '{"door": 0.85, "default": 0.3}'}))
    image = np.zeros((32, 64, 3), np.uint8)
    strong, weak = det.detect_split(image, 0.05)
    plain = det(image)
    assert strong.class_names == plain.class_names and np.array_equal(strong.scores, plain.scores)
    assert np.array_equal(strong.masks, plain.masks)
    assert strong.class_names == ("door", "bench")  # 0.9 door, 0.7 bench
    np.testing.assert_allclose(weak.scores, [0.6, 0.1], rtol=1e-6)  # under door's 0.85, from 0.05 up
    assert weak.class_names == ("door", "door")
    np.testing.assert_allclose(det.detect_split(image, 0.3)[1].scores, [0.6], rtol=1e-6)
    _strong, none = det.detect_split(image, 1.0)
    assert len(none) == 0 and _strong.class_names == strong.class_names
