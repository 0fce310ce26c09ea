"""INT8 export on a tiny real ONNX graph: the nodes named by ``--int8-exclude`` stay in FP32, the others are
quantised, and a pattern that matches nothing is an error (onnxruntime's quantiser; no torch needed)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime.quantization")

from models.export import excluded_nodes, export_int8  # noqa: E402

S = 32


def _two_convs(path: Path) -> Path:
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(0)
    w1 = numpy_helper.from_array(rng.normal(size=(8, 3, 3, 3)).astype(np.float32), "w1")
    w2 = numpy_helper.from_array(rng.normal(size=(4, 8, 1, 1)).astype(np.float32), "w2")
    nodes = [
        helper.make_node("Conv", ["images", "w1"], ["h"], name="/model.0/conv/Conv", pads=[1, 1, 1, 1]),
        helper.make_node("Relu", ["h"], ["r"], name="/model.0/act/Relu"),
        helper.make_node("Conv", ["r", "w2"], ["out"], name="/model.17/dfl/conv/Conv"),
    ]
    graph = helper.make_graph(
        nodes, "two", [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, S, S])],
        [helper.make_tensor_value_info("out", TensorProto.FLOAT, [1, 4, S, S])], [w1, w2])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.save(model, str(path))
    return path


def _dataset(root: Path) -> Path:
    (root / "images" / "train").mkdir(parents=True)
    rng = np.random.default_rng(1)
    for i in range(4):
        cv2.imwrite(str(root / "images" / "train" / f"{i}.jpg"), rng.integers(0, 255, (40, 48, 3), dtype=np.uint8))
    return root


def _quantised_convs(path: Path) -> set[str]:
    """Convs whose weight arrives through a DequantizeLinear (i.e. was quantised)."""
    g = onnx.load(str(path)).graph
    dq_out = {n.output[0] for n in g.node if n.op_type == "DequantizeLinear"}
    return {n.name for n in g.node if n.op_type == "Conv" and n.input[1] in dq_out}


def test_excluded_convs_stay_fp32_and_the_rest_are_quantised(tmp_path: Path) -> None:
    fp32, data = _two_convs(tmp_path / "m.onnx"), _dataset(tmp_path / "ds")
    every = export_int8(fp32, data, S, tmp_path / "all-int8.onnx", n_calib=4, exclude=(), fp32_stem=False)
    assert _quantised_convs(every) == {"/model.0/conv/Conv", "/model.17/dfl/conv/Conv"}
    kept = export_int8(fp32, data, S, tmp_path / "kept-int8.onnx", n_calib=4, calibrate="percentile",
                       fp32_stem=False)  # the DFL is kept by default
    assert _quantised_convs(kept) == {"/model.0/conv/Conv"}
    meta = {p.key: p.value for p in onnx.load(str(kept)).metadata_props}
    assert meta["semmap_fp32_nodes"] == '["/model.17/dfl/conv/Conv"]' and meta["semmap_calibration"] == "percentile"
    default = export_int8(fp32, data, S, tmp_path / "default-int8.onnx", n_calib=4)  # + the stem, in FP32
    assert _quantised_convs(default) == set()
    meta = {p.key: p.value for p in onnx.load(str(default)).metadata_props}
    assert meta["semmap_fp32_nodes"] == '["/model.17/dfl/conv/Conv", "/model.0/conv/Conv"]'


def test_clip_after_a_quantised_conv_folds_into_its_output_range(tmp_path: Path) -> None:
    import onnxruntime as ort
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(3)
    w1 = numpy_helper.from_array(rng.normal(size=(8, 3, 3, 3)).astype(np.float32), "w1")
    w2 = numpy_helper.from_array(rng.normal(size=(8, 8, 1, 1)).astype(np.float32), "w2")
    w3 = numpy_helper.from_array(rng.normal(size=(4, 8, 1, 1)).astype(np.float32), "w3")
    lo, hi = (numpy_helper.from_array(np.array(v, dtype=np.float32), n) for v, n in ((0.0, "lo"), (6.0, "hi")))
    nodes = [
        helper.make_node("Conv", ["images", "w1"], ["a"], name="/model.0/conv/Conv", pads=[1, 1, 1, 1]),
        helper.make_node("Conv", ["a", "w2"], ["b"], name="/model.1/conv/Conv"),
        helper.make_node("Clip", ["b", "lo", "hi"], ["c"], name="/model.1/act/Clip"),
        helper.make_node("Conv", ["c", "w3"], ["out"], name="/model.2/conv/Conv"),
    ]
    graph = helper.make_graph(
        nodes, "relu6", [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, S, S])],
        [helper.make_tensor_value_info("out", TensorProto.FLOAT, [1, 4, S, S])], [w1, w2, w3, lo, hi])
    fp32 = tmp_path / "m.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(fp32))
    data = _dataset(tmp_path / "ds")
    conv_only = export_int8(fp32, data, S, tmp_path / "conv-int8.onnx", n_calib=4, op_types=("Conv",), exclude=())
    with_clip = export_int8(fp32, data, S, tmp_path / "clip-int8.onnx", n_calib=4, exclude=())
    count = {f.name: sum(n.op_type == "QuantizeLinear" for n in onnx.load(str(f)).graph.node)
             for f in (conv_only, with_clip)}
    assert count[with_clip.name] < count[conv_only.name]  # one Q/DQ pair fewer: the Clip's range is the conv's
    assert not any(n.op_type == "Clip" for n in onnx.load(str(with_clip)).graph.node)
    x = cv2.imread(str(next((data / "images" / "train").glob("*.jpg"))))
    x = cv2.resize(x, (S, S)).transpose(2, 0, 1)[None].astype(np.float32) / 255
    ref, a, b = (ort.InferenceSession(str(f), providers=["CPUExecutionProvider"]).run(None, {"images": x})[0]
                 for f in (fp32, conv_only, with_clip))
    scale = float(np.abs(ref).max())
    assert np.abs(b - ref).max() < 0.05 * scale and np.abs(a - ref).max() < 0.05 * scale  # same network, quantised


def test_the_stem_is_the_convolution_on_the_input(tmp_path: Path) -> None:
    from models.export import input_convs

    assert input_convs(_two_convs(tmp_path / "m.onnx")) == ["/model.0/conv/Conv"]


def test_the_cli_keeps_the_dfl_unless_told_otherwise() -> None:
    from models.export import DFL, _exclusions

    assert _exclusions([]) == (DFL,) and _exclusions(["none"]) == () and _exclusions(["/proto/"]) == ("/proto/",)


def test_an_exclusion_that_matches_nothing_is_an_error(tmp_path: Path) -> None:
    fp32 = _two_convs(tmp_path / "m.onnx")
    assert excluded_nodes(fp32, ("/model.0/", "Relu")) == ["/model.0/conv/Conv", "/model.0/act/Relu"]
    with pytest.raises(ValueError, match="matches no node"):
        excluded_nodes(fp32, ("/model.99/",))


def _dfl_head(path: Path, anchors: int = 50) -> Path:
    """ultralytics' DFL as it exports: (1, 64, A) -> (1, 4, 16, A) -> transpose -> softmax(axis 1) -> 1x1 conv."""
    from onnx import TensorProto, helper, numpy_helper

    w = numpy_helper.from_array(np.arange(16, dtype=np.float32).reshape(1, 16, 1, 1), "model.17.dfl.conv.weight")
    s1 = numpy_helper.from_array(np.array([1, 4, 16, anchors], dtype=np.int64), "s1")
    s2 = numpy_helper.from_array(np.array([1, 4, anchors], dtype=np.int64), "s2")
    nodes = [
        helper.make_node("Reshape", ["x", "s1"], ["r"], name="/model.17/dfl/Reshape"),
        helper.make_node("Transpose", ["r"], ["t"], name="/model.17/dfl/Transpose", perm=[0, 2, 1, 3]),
        helper.make_node("Softmax", ["t"], ["sm"], name="/model.17/dfl/Softmax", axis=1),
        helper.make_node("Conv", ["sm", "model.17.dfl.conv.weight"], ["c"], name="/model.17/dfl/conv/Conv"),
        helper.make_node("Reshape", ["c", "s2"], ["y"], name="/model.17/dfl/Reshape_1"),
    ]
    graph = helper.make_graph(
        nodes, "dfl", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 64, anchors])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 4, anchors])], [w, s1, s2])
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)]), str(path))
    return path


def test_the_dfl_rewrite_computes_the_same_boxes_with_a_last_axis_softmax(tmp_path: Path) -> None:
    import onnxruntime as ort

    from models.export import rewrite_dfl_file

    path = _dfl_head(tmp_path / "dfl.onnx")
    x = np.random.default_rng(2).normal(scale=3.0, size=(1, 64, 50)).astype(np.float32)
    before = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
    assert rewrite_dfl_file(path)
    g = onnx.load(str(path)).graph
    assert [(n.op_type, [a.i for a in n.attribute if a.name == "axis"]) for n in g.node if n.op_type == "Softmax"] \
        == [("Softmax", [-1])]
    assert not any(n.op_type == "Conv" for n in g.node)
    after = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
    assert after.shape == before.shape == (1, 4, 50)
    np.testing.assert_allclose(after, before, rtol=1e-5, atol=1e-5)
    assert before.min() >= 0.0 and before.max() <= 15.0 and before.std() > 0.5  # a real distance, not zeros
    assert not rewrite_dfl_file(path)  # idempotent: nothing left to rewrite
    assert {p.key: p.value for p in onnx.load(str(path)).metadata_props}["semmap_dfl"] == "last-axis"
