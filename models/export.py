"""Export a trained checkpoint to ONNX: FP32 and INT8 QDQ (training venv: torch, ultralytics, onnxruntime).

    PYTHONPATH=. .venv-train/bin/python -m models.export --weights runs/train/msyolo/weights/best.pt \\
        --data out/dataset --imgsz 320 --out models/weights/msyolo-320

writes ``<out>.onnx`` (FP32, opset 17, static 1x3xSxS) and ``<out>-int8.onnx``: static QDQ quantisation with
unsigned 8-bit activations and per-channel signed 8-bit weights, calibrated (min-max) on letterboxed
training images. ``--from-onnx FP32.onnx`` quantises an exported FP32 file again, at the input size in its metadata.

The weights use 7 of their 8 bits (onnxruntime's ``reduce_range``) unless ``--full-range``: onnxruntime's x86
u8s8 convolution multiplies activation/weight byte pairs and adds each pair into a signed 16-bit lane
(``vpmaddubsw``) on CPUs without VNNI (AVX2, pre-VNNI AVX-512), which saturates when both pairs are large
(255 x 127 x 2 > 32767). Measured on an AVX2-only AMD EPYC: an 84-epoch MS-YOLO INT8 file with full-range
weights scored mask mAP50 0.591 against its FP32 file's 0.696 (0.696 for both on the machine that exported it).
With 7-bit weights a pair sums to at most 255 x 64 x 2 = 32640, which no kernel saturates: 0.687.

Convolutions and ReLU6 (``Clip``) are quantised by default: measured here on MS-YOLO at 320 (one thread, same
run) QDQ on every supported op was barely faster than FP32 (36.4 vs 37.1 ms; the Q/DQ pairs around SiLU, Add,
Concat cost what int8 saves), convolutions only 24.7 ms, convolutions + the attention MatMuls 26.6 ms
(an untrained checkpoint, training running beside it: ratios only). Adding ``Clip`` lets onnxruntime's quantiser
drop each backbone ReLU6 into the range of its convolution's uint8 output (one Q/DQ pair fewer per convolution),
and the stem (3 input channels) stays FP32. A 94-epoch MS-YOLO, 2 threads, one run with training paused
(``semmap model bench``, network median): convolutions only 16.1 ms, + Clip 14.0, + FP32 stem 13.3; mask mAP50
(ultralytics / semmap's evaluator) 0.712 / 0.716, 0.724 / 0.721, 0.718 / 0.720; FP32 0.714 / 0.721.

The box decoder (the head's DFL: a softmax over 16 bins and a fixed 1x1 convolution with weights 0..15) stays in
FP32 by default (``DFL`` below; ``--int8-exclude`` with other patterns replaces it, ``--int8-exclude none``
quantises it too): quantised, its weights 0..15 on a 7-bit grid become 0, 0.95, 1.90, 3.10, ... and its output
is rounded to 1/17 of a bin, which moves box edges by up to ~2 px at stride 32. Measured on a 94-epoch MS-YOLO (one run,
ultralytics' validator on out/dataset2's 300 val frames): mask mAP50 FP32 0.714, INT8 with the DFL quantised
0.699, with the DFL in FP32 0.712; also keeping the head's last 1x1 convolutions and the mask prototypes in FP32
gave 0.710, percentile calibration 0.725 (semmap's evaluator: 0.715 against min-max's 0.716, so min-max stays);
onnxruntime's entropy calibration gave the same ranges as min-max, so it is not offered.

The DFL's softmax is also rewritten to run over the last axis (:func:`last_axis_dfl`, same arithmetic, outputs
identical on the shipped files): as exported it ran over axis 1 and took 7.5 % of MS-YOLO INT8's time at 320.

Both carry ultralytics' metadata (``names``, ``imgsz``, ``stride``, ``task``) plus
``semmap_classes`` / ``semmap_imgsz`` / ``semmap_precision`` that :class:`engine.detect.OnnxDetector` reads.
"""

from __future__ import annotations

import argparse
import json
import random
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np


def _set_metadata(path: Path, extra: dict[str, str]) -> None:
    import onnx

    model = onnx.load(str(path))
    _put_metadata(model, extra)
    onnx.save(model, str(path))


def _put_metadata(model: Any, extra: dict[str, str]) -> None:
    import onnx

    props = {p.key: p.value for p in model.metadata_props}
    props.update(extra)
    del model.metadata_props[:]
    for k, v in props.items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))


def last_axis_dfl(model: Any) -> bool:
    """Rewrite the head's DFL in place so that its softmax runs over the last axis; True if it was rewritten.

    ultralytics exports ``Reshape(1,4,16,A) -> Transpose(0,2,1,3) -> Softmax(axis=1) -> Conv(16->1, weights
    0..15)``; onnxruntime's softmax over a non-last axis transposes internally and cost 7.5 % of MS-YOLO's INT8
    time at 320 (one thread, profiled). This writes ``Transpose(0,1,3,2) -> Softmax(axis=-1) -> MatMul(16x1)``,
    the same arithmetic (outputs identical on the shipped files). A graph without that pattern is left alone."""
    from onnx import helper, numpy_helper

    g = model.graph
    nodes = list(g.node)
    soft = [n for n in nodes if n.op_type == "Softmax" and "/dfl/" in n.name
            and any(a.name == "axis" and a.i == 1 for a in n.attribute)]
    if len(soft) != 1:
        return False
    sm = soft[0]
    tr = next((n for n in nodes if sm.input[0] in n.output), None)
    conv = [n for n in nodes if sm.output[0] in n.input]
    if tr is None or tr.op_type != "Transpose" or len(conv) != 1 or conv[0].op_type != "Conv":
        return False
    if [list(a.ints) for a in tr.attribute if a.name == "perm"] != [[0, 2, 1, 3]]:
        return False
    inits = {i.name: i for i in g.initializer}
    if conv[0].input[1] not in inits or len(conv[0].input) > 2:
        return False
    w = numpy_helper.to_array(inits[conv[0].input[1]])
    if w.ndim != 4 or w.shape[0] != 1 or w.shape[2:] != (1, 1):
        return False
    base = sm.name.rsplit("/", 1)[0]
    wname = f"{conv[0].input[1]}.matmul"
    g.initializer.append(numpy_helper.from_array(np.ascontiguousarray(w.reshape(1, -1).T), wname))
    new = [
        helper.make_node("Transpose", [tr.input[0]], [f"{base}/TransposeLast_output_0"], name=f"{base}/TransposeLast",
                         perm=[0, 1, 3, 2]),
        helper.make_node("Softmax", [f"{base}/TransposeLast_output_0"], [f"{base}/SoftmaxLast_output_0"],
                         name=f"{base}/SoftmaxLast", axis=-1),
        helper.make_node("MatMul", [f"{base}/SoftmaxLast_output_0", wname], [conv[0].output[0]],
                         name=f"{base}/conv/MatMul"),
    ]
    at = nodes.index(tr)
    old_outputs = {tr.output[0], sm.output[0], conv[0].output[0]}
    for n in (tr, sm, conv[0]):
        g.node.remove(n)
    for k, n in enumerate(new):
        g.node.insert(at + k, n)
    if conv[0].input[1] not in {x for n in g.node for x in n.input}:
        g.initializer.remove(inits[conv[0].input[1]])
    for vi in [v for v in g.value_info if v.name in old_outputs]:
        g.value_info.remove(vi)  # shapes changed (the MatMul's output is 1x4xAx1); the Reshape after it is as before
    return True


def rewrite_dfl_file(path: Path) -> bool:
    """:func:`last_axis_dfl` on an ONNX file, saved in place (metadata ``semmap_dfl: last-axis``)."""
    import onnx

    model = onnx.load(str(path))
    if not last_axis_dfl(model):
        return False
    _put_metadata(model, {"semmap_dfl": "last-axis"})
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return True


def export_fp32(weights: Path, imgsz: int, out: Path) -> Path:
    """ultralytics' ONNX export (opset 17, static shape, no simplifier), renamed to ``out``."""
    from ultralytics import YOLO

    import models.msyolo  # noqa: F401  (the checkpoint pickles models.msyolo.MSYOLOSeg)

    model = YOLO(str(weights), task="segment")
    f = Path(model.export(format="onnx", imgsz=imgsz, opset=17, dynamic=False, simplify=False, half=False,
                          batch=1, device="cpu"))
    out.parent.mkdir(parents=True, exist_ok=True)
    shutil.move(str(f), out)
    names = model.names
    classes = [str(names[k]) for k in sorted(names)]
    _set_metadata(out, {"semmap_classes": json.dumps(classes), "semmap_imgsz": str(imgsz), "semmap_precision": "fp32"})
    rewrite_dfl_file(out)
    return out


def calibration_images(data_dir: Path, n: int, seed: int = 0) -> list[Path]:
    imgs = sorted((data_dir / "images" / "train").glob("*.jpg"))
    if not imgs:
        raise SystemExit(f"semmap: error: no training images under {data_dir / 'images' / 'train'} to calibrate on")
    random.Random(seed).shuffle(imgs)
    return imgs[:n]


class _Reader:
    """onnxruntime CalibrationDataReader over letterboxed RGB training images."""

    def __init__(self, images: list[Path], imgsz: int, input_name: str) -> None:
        self.images, self.imgsz, self.input_name = images, imgsz, input_name
        self._it: Iterator[dict[str, Any]] = self._gen()

    def _gen(self) -> Iterator[dict[str, Any]]:
        import cv2

        from engine.detect.onnx_detector import letterbox

        for p in self.images:
            bgr = cv2.imread(str(p))
            boxed, _ = letterbox(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), self.imgsz)
            x = np.ascontiguousarray(boxed.transpose(2, 0, 1)[None], dtype=np.float32) / np.float32(255.0)
            yield {self.input_name: x}

    def get_next(self) -> dict[str, Any] | None:
        return next(self._it, None)

    def rewind(self) -> None:
        self._it = self._gen()


DFL = "/model.[0-9]+/dfl/"  # the Segment head's box decoder, in MS-YOLO (model.17) and YOLOv8n-seg (model.22)


def excluded_nodes(model_path: Path, patterns: tuple[str, ...]) -> list[str]:
    """Names of the graph's nodes that match any of the regular expressions (``re.search``); an error names a
    pattern that matches nothing, so a typo cannot silently quantise everything."""
    import re

    import onnx

    names = [n.name for n in onnx.load(str(model_path), load_external_data=False).graph.node]
    out: list[str] = []
    for pat in patterns:
        rx = re.compile(pat)
        hit = [n for n in names if rx.search(n)]
        if not hit:
            raise ValueError(f"--int8-exclude {pat!r} matches no node of {model_path}")
        out += [n for n in hit if n not in out]
    return out


def input_convs(model_path: Path) -> list[str]:
    """The convolutions that read the graph's input image (the stem)."""
    import onnx

    g = onnx.load(str(model_path), load_external_data=False).graph
    inputs = {i.name for i in g.input}
    return [n.name for n in g.node if n.op_type == "Conv" and n.input and n.input[0] in inputs]


INT8_OPS = ("Conv", "Clip")


def export_int8(fp32: Path, data_dir: Path, imgsz: int, out: Path, n_calib: int = 200,
                op_types: tuple[str, ...] = INT8_OPS, reduce_range: bool = True,
                exclude: tuple[str, ...] = (DFL,), calibrate: str = "minmax", fp32_stem: bool = True) -> Path:
    """Static QDQ INT8 (uint8 activations, per-channel int8 weights), calibrated on training images;
    ``reduce_range``: weights in [-64, 64], which no x86 kernel saturates (see the module's notes);
    ``exclude``: regular expressions for node names kept in FP32 (default: the DFL box decoder, the module's
    notes; a pattern that matches nothing is a ValueError); ``calibrate``: minmax or percentile; ``fp32_stem``:
    the convolutions on the input image stay FP32 (3 input channels: int8 gains nothing there, see the notes)."""
    import onnxruntime as ort
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "fp32.onnx"
        shutil.copy(fp32, src)
        rewrite_dfl_file(src)  # an FP32 file exported before the rewrite existed still gives the faster INT8 graph
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
        input_name = ort.InferenceSession(str(pre), providers=["CPUExecutionProvider"]).get_inputs()[0].name
        reader = _Reader(calibration_images(data_dir, n_calib), imgsz, input_name)
        keep = excluded_nodes(pre, exclude) if exclude else []
        keep += [n for n in (input_convs(pre) if fp32_stem else []) if n not in keep]
        method = {"minmax": CalibrationMethod.MinMax, "percentile": CalibrationMethod.Percentile}[calibrate]
        quantize_static(
            str(pre), str(out), reader,
            quant_format=QuantFormat.QDQ,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            per_channel=True,
            calibrate_method=method,
            op_types_to_quantize=list(op_types),
            nodes_to_exclude=keep,
            reduce_range=reduce_range,
            extra_options={"ActivationSymmetric": False, "WeightSymmetric": True},
        )
    _set_metadata(out, {"semmap_precision": "int8-qdq", "semmap_calibration_images": str(n_calib),
                        "semmap_quantized_ops": json.dumps(list(op_types)),
                        "semmap_weight_bits": "7" if reduce_range else "8",
                        "semmap_fp32_nodes": json.dumps(keep), "semmap_calibration": calibrate})
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--weights", help="ultralytics checkpoint (best.pt)")
    src.add_argument("--from-onnx", metavar="FP32.onnx",
                     help="an exported FP32 file: quantise it again instead of exporting (writes OUT-int8.onnx only)")
    p.add_argument("--data", required=True, help="dataset folder (its training images calibrate INT8)")
    p.add_argument("--imgsz", type=int, default=None, help="input size (default 320; with --from-onnx, the file's own)")
    p.add_argument("--out", required=True, help="output path without suffix: writes OUT.onnx and OUT-int8.onnx")
    p.add_argument("--calib-images", type=int, default=200)
    p.add_argument("--no-int8", action="store_true")
    p.add_argument("--int8-ops", nargs="+", default=list(INT8_OPS), metavar="OP",
                   help="ONNX op types to quantise (default: Conv Clip, so ReLU6 folds into the convolution; "
                        "e.g. Conv Clip MatMul)")
    p.add_argument("--int8-stem", action="store_true",
                   help="quantise the convolutions on the input image too (default: FP32, the module's notes)")
    p.add_argument("--int8-exclude", nargs="+", default=[], metavar="REGEX",
                   help="keep the nodes whose names match (re.search) in FP32; default: the DFL box decoder "
                        f"({DFL}); 'none' quantises every --int8-ops node")
    p.add_argument("--calibrate", choices=["minmax", "percentile"], default="minmax",
                   help="activation range calibration (default: minmax)")
    p.add_argument("--full-range", action="store_true",
                   help="8-bit weights instead of 7: accurate only on CPUs with VNNI (the module's notes)")


def _exclusions(given: list[str]) -> tuple[str, ...]:
    if not given:
        return (DFL,)
    return () if given == ["none"] else tuple(given)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="semmap model export", description=__doc__.split("\n")[0])
    add_arguments(p)
    a = p.parse_args(argv)
    out = Path(a.out)
    if a.from_onnx:
        fp32 = Path(a.from_onnx)
        if not fp32.is_file():
            p.error(f"--from-onnx: {fp32} does not exist")
        if a.no_int8:
            p.error("--from-onnx only quantises: it cannot go with --no-int8")
        import onnx

        meta = {m.key: m.value for m in onnx.load(str(fp32), load_external_data=False).metadata_props}
        if meta.get("semmap_precision", "fp32") != "fp32":
            p.error(f"--from-onnx: {fp32} is {meta['semmap_precision']}, not an FP32 export")
        own = int(meta["semmap_imgsz"]) if meta.get("semmap_imgsz", "").isdigit() else None
        if a.imgsz is not None and own is not None and a.imgsz != own:
            p.error(f"--from-onnx: {fp32} takes {own} px input, not --imgsz {a.imgsz}")
        a.imgsz = a.imgsz or own or 320
        out.parent.mkdir(parents=True, exist_ok=True)
    else:
        a.imgsz = a.imgsz or 320
        fp32 = export_fp32(Path(a.weights), a.imgsz, out.with_name(out.name + ".onnx"))
        print(f"FP32: {fp32} ({fp32.stat().st_size / 1e6:.1f} MB)")
    if not a.no_int8:
        try:
            q = export_int8(fp32, Path(a.data), a.imgsz, out.with_name(out.name + "-int8.onnx"), a.calib_images,
                            tuple(a.int8_ops), reduce_range=not a.full_range,
                            exclude=_exclusions(a.int8_exclude), calibrate=a.calibrate,
                            fp32_stem=not a.int8_stem)
        except ValueError as e:
            p.error(str(e))
        print(f"INT8 QDQ: {q} ({q.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
