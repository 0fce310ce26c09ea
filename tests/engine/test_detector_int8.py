"""The shipped INT8 detector finds what its FP32 original finds, on this machine's CPU.

onnxruntime's x86 u8s8 convolution saturates on CPUs without VNNI when the weights use all 8 bits (see
``models/export.py``); the shipped INT8 files use 7-bit weights so that they compute the same on every x86
CPU. This test runs both files on rendered frames of an unseen validation building (1034) and fails where the
INT8 file loses FP32's detections: measured on an AVX2-only CPU, the earlier full-range stage-6 MS-YOLO file
matched 58 of 71 FP32 detections (0.82), the 7-bit file 67 of 71 (0.94); YOLOv8n-seg 64 and 65 of 65.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from engine.detect.onnx_detector import OnnxDetector, cpu_has_vnni, saturation_risk
from tests.engine.helpers import validation_frames

WEIGHTS = Path(__file__).parents[2] / "models" / "weights"


@pytest.fixture(scope="module")
def frames() -> list[np.ndarray]:
    return validation_frames()


def _matched(ref: OnnxDetector, other: OnnxDetector, frames: list[np.ndarray]) -> tuple[int, int]:
    """(FP32 detections, those the other model also finds: same class, mask IoU >= 0.5)."""
    total = found = 0
    for img in frames:
        a, b = ref(img), other(img)
        for k in range(len(a)):
            total += 1
            ious = [
                (a.masks[k] & b.masks[j]).sum() / max((a.masks[k] | b.masks[j]).sum(), 1)
                for j in range(len(b))
                if b.class_names[j] == a.class_names[k]
            ]
            found += max(ious, default=0.0) >= 0.5
    return total, found


def test_every_shipped_int8_file_has_7_bit_weights() -> None:
    files = sorted(WEIGHTS.glob("*-int8.onnx"))
    assert len(files) == 4
    for f in files:
        assert OnnxDetector(f).info.metadata.get("semmap_weight_bits") == "7", f"{f.name} needs 7-bit weights"


def test_every_shipped_int8_file_decodes_boxes_in_fp32() -> None:
    # quantised, the DFL's fixed 0..15 weights land on a 7-bit grid (1 -> 0.95, 3 -> 3.10) and stage 7's mask
    # mAP50 fell 1.5 points instead of 0.2 (models/export.py)
    onnx = pytest.importorskip("onnx")
    for f in sorted(WEIGHTS.glob("*-int8.onnx")):
        g = onnx.load(str(f)).graph
        dq_out = {n.output[0] for n in g.node if n.op_type == "DequantizeLinear"}
        dfl = [n for n in g.node if n.op_type in ("Conv", "MatMul") and "/dfl/" in n.name]
        assert len(dfl) == 1, f"{f.name}: no DFL convolution found"
        assert not set(dfl[0].input) & dq_out, f"{f.name}: the DFL convolution is quantised"
        assert sum(n.op_type == "Conv" and n.input[1] in dq_out for n in g.node) > 50, f"{f.name}: barely quantised"


def test_every_shipped_file_runs_the_dfl_softmax_over_the_last_axis() -> None:
    # models.export.last_axis_dfl: the exported softmax over axis 1 cost 7.5 % of MS-YOLO INT8's time at 320
    onnx = pytest.importorskip("onnx")
    for f in sorted(WEIGHTS.glob("*.onnx")):
        m = onnx.load(str(f))
        soft = [n for n in m.graph.node if n.op_type == "Softmax" and "/dfl/" in n.name]
        assert [[a.i for a in n.attribute if a.name == "axis"] for n in soft] == [[-1]], f.name
        assert {p.key: p.value for p in m.metadata_props}.get("semmap_dfl") == "last-axis", f.name


@pytest.mark.parametrize("name", ["msyolo-320", "yolov8n-seg-320"])
def test_shipped_int8_finds_what_fp32_finds_on_this_cpu(name: str, frames: list[np.ndarray]) -> None:
    # the network's own masks (exclusive ones share pixels out by small logit differences, a post-process this
    # test is not about)
    ref, q = (OnnxDetector(WEIGHTS / f"{name}{s}.onnx", conf=0.3, exclusive_masks=False) for s in ("", "-int8"))
    total, found = _matched(ref, q, frames)
    assert total >= 20, f"too few FP32 detections ({total}) to compare"
    assert found / total >= 0.9, f"INT8 matched only {found} of {total} FP32 detections (cpu_has_vnni={cpu_has_vnni()})"
    # ... and adds little that FP32 does not find (measured: MS-YOLO 65 of 74 INT8 detections found by FP32,
    # YOLOv8n-seg 70 of 72)
    total, found = _matched(q, ref, frames)
    assert found / total >= 0.8, f"FP32 found only {found} of {total} INT8 detections"


def test_a_full_range_int8_file_is_warned_about_once_on_a_cpu_without_vnni(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    import shutil

    import engine.detect.onnx_detector as od

    monkeypatch.setattr(od, "_host_vnni", lambda: False)
    monkeypatch.setattr(od, "_WARNED", set())
    onnx = pytest.importorskip("onnx")
    seven = tmp_path / "seven.onnx"
    shutil.copy(WEIGHTS / "msyolo-320-int8.onnx", seven)
    model = onnx.load(str(seven))
    kept = [p for p in model.metadata_props if p.key != "semmap_weight_bits"]  # as files before session 9
    del model.metadata_props[:]
    model.metadata_props.extend(kept)
    full = tmp_path / "full.onnx"
    onnx.save(model, str(full))
    with caplog.at_level("WARNING", logger="semmap.detector"):
        OnnxDetector(seven)
        assert caplog.records == []
        OnnxDetector(full)
        OnnxDetector(full)
    assert len(caplog.records) == 1 and "no VNNI" in caplog.records[0].getMessage()
    monkeypatch.setattr(od, "_host_vnni", lambda: True)
    monkeypatch.setattr(od, "_WARNED", set())
    caplog.clear()
    OnnxDetector(full)
    assert caplog.records == []



def test_cpu_flags_decide_the_saturation_warning() -> None:
    avx2 = "processor\t: 0\nflags\t\t: fpu sse2 avx avx2 fma\n"
    vnni = "processor\t: 0\nflags\t\t: fpu sse2 avx avx2 avx512f avx512_vnni\n"
    assert cpu_has_vnni(avx2) is False and cpu_has_vnni(vnni) is True
    assert cpu_has_vnni("processor\t: 0\nFeatures\t: fp asimd\n") is None  # not x86 flags: unknown
    full = {"semmap_precision": "int8-qdq"}
    assert saturation_risk(full, avx2) and not saturation_risk(full, vnni)
    assert not saturation_risk({**full, "semmap_weight_bits": "7"}, avx2)
    assert not saturation_risk({"semmap_precision": "fp32"}, avx2)


def test_cpu_flags_pick_the_shipped_precision(monkeypatch: pytest.MonkeyPatch) -> None:
    """`--detector model` / SEMMAP_DETECTOR=model run INT8 where the CPU has VNNI (or cannot be told) and FP32 on
    an x86 CPU without it, where INT8 is slower; both files carry the same tuned thresholds and rules."""
    from engine.detect import onnx_detector as od

    avx2 = "processor\t: 0\nflags\t\t: fpu sse2 avx avx2 fma\n"
    vnni = "processor\t: 0\nflags\t\t: fpu sse2 avx avx2 avx512f avx512_vnni\n"
    assert od.default_model(avx2) == WEIGHTS / "msyolo-320.onnx"
    assert od.default_model(vnni) == WEIGHTS / "msyolo-320-int8.onnx"
    assert od.default_model("processor\t: 0\nFeatures\t: fp asimd\n") == WEIGHTS / "msyolo-320-int8.onnx"
    monkeypatch.delenv("SEMMAP_DETECTOR_MODEL", raising=False)
    for host, name in ((False, "msyolo-320.onnx"), (True, "msyolo-320-int8.onnx"), (None, "msyolo-320-int8.onnx")):
        monkeypatch.setattr(od, "_host_vnni", lambda host=host: host)
        assert od.resolve_model_path("model") == WEIGHTS / name
    monkeypatch.setenv("SEMMAP_DETECTOR_MODEL", str(WEIGHTS / "yolov8n-seg-320.onnx"))  # the override still wins
    assert od.resolve_model_path("model") == WEIGHTS / "yolov8n-seg-320.onnx"
    fp32, int8 = (OnnxDetector(WEIGHTS / n) for n in ("msyolo-320.onnx", "msyolo-320-int8.onnx"))
    assert fp32.class_conf and fp32.class_conf == int8.class_conf
    assert fp32.class_confirm and fp32.class_confirm == int8.class_confirm
    assert fp32.class_names == int8.class_names and fp32.input_size == int8.input_size
