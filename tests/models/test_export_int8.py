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
    every = export_int8(fp32, data, S, tmp_path / "all-int8.onnx", n_calib=4, exclude=())
    assert _quantised_convs(every) == {"/model.0/conv/Conv", "/model.17/dfl/conv/Conv"}
    kept = export_int8(fp32, data, S, tmp_path / "kept-int8.onnx", n_calib=4, calibrate="percentile")  # DFL default
    assert _quantised_convs(kept) == {"/model.0/conv/Conv"}
    meta = {p.key: p.value for p in onnx.load(str(kept)).metadata_props}
    assert meta["semmap_fp32_nodes"] == '["/model.17/dfl/conv/Conv"]' and meta["semmap_calibration"] == "percentile"


def test_the_cli_keeps_the_dfl_unless_told_otherwise() -> None:
    from models.export import DFL, _exclusions

    assert _exclusions([]) == (DFL,) and _exclusions(["none"]) == () and _exclusions(["/proto/"]) == ("/proto/",)


def test_an_exclusion_that_matches_nothing_is_an_error(tmp_path: Path) -> None:
    fp32 = _two_convs(tmp_path / "m.onnx")
    assert excluded_nodes(fp32, ("/model.0/", "Relu")) == ["/model.0/conv/Conv", "/model.0/act/Relu"]
    with pytest.raises(ValueError, match="matches no node"):
        excluded_nodes(fp32, ("/model.99/",))
