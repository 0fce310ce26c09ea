"""MS-YOLO and the YOLOv8n-seg baseline: shapes and parameter counts (needs torch + ultralytics; skipped without).

Run where the training extra is installed: ``PYTHONPATH=. .venv-train/bin/python -m pytest tests/models``.
"""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("ultralytics")

from models.msyolo import SHViTBlock, build  # noqa: E402

# Counted from the built models (nc = 6, BN unfused); see `semmap model info` for the paper comparison.
MSYOLO_PARAMS = 1_752_562
YOLOV8N_SEG_PARAMS = 3_264_786


@pytest.fixture(scope="module")
def msyolo() -> object:
    return build("msyolo", nc=6).eval()


def _outputs(model: object, x: object) -> dict[int, tuple[int, ...]]:
    shapes: dict[int, tuple[int, ...]] = {}
    hooks = [m.register_forward_hook(lambda _m, _i, o, i=i: shapes.__setitem__(i, tuple(o.shape)))
             for i, m in enumerate(model.model[:-1])]  # type: ignore[attr-defined]
    with torch.no_grad():
        model(x)  # type: ignore[operator]
    for h in hooks:
        h.remove()
    return shapes


def test_mobilenetv4_trunk_gives_strides_4_8_16_32_with_32_64_96_128_channels(msyolo: object) -> None:
    s = _outputs(msyolo, torch.zeros(1, 3, 320, 320))
    assert [s[i] for i in range(4)] == [(1, 32, 80, 80), (1, 64, 40, 40), (1, 96, 20, 20), (1, 128, 10, 10)]
    assert s[4] == (1, 32, 10, 10)  # SPPF 128 -> 32 at n


def test_neck_feeds_the_head_32_64_96_channels_at_strides_8_16_32(msyolo: object) -> None:
    s = _outputs(msyolo, torch.zeros(1, 3, 640, 640))
    assert (s[10], s[13], s[16]) == ((1, 32, 80, 80), (1, 64, 40, 40), (1, 96, 20, 20))
    head = msyolo.model[-1]  # type: ignore[attr-defined]
    assert (head.nc, head.nm, head.npr) == (6, 32, 64)
    assert msyolo.stride.tolist() == [8.0, 16.0, 32.0]  # type: ignore[attr-defined]


def test_export_outputs_are_boxes_scores_coefficients_and_64x64_prototypes_at_320() -> None:
    m = build("msyolo", nc=6).eval()
    with torch.no_grad():
        preds, _protos = m(torch.zeros(1, 3, 320, 320))
    y = preds if isinstance(preds, torch.Tensor) else preds[0]
    assert tuple(y.shape) == (1, 4 + 6 + 32, 2100)  # 40^2 + 20^2 + 10^2 anchors


def test_parameter_counts_are_pinned() -> None:
    assert sum(p.numel() for p in build("msyolo", nc=6).parameters()) == MSYOLO_PARAMS
    assert sum(p.numel() for p in build("yolov8n-seg", nc=6).parameters()) == YOLOV8N_SEG_PARAMS


def test_shvit_block_starts_as_identity_and_attends_to_the_first_pdim_channels() -> None:
    block = SHViTBlock(96).eval()
    assert block.mixer.m.pdim == 64 and SHViTBlock(16).mixer.m.pdim == 16
    x = torch.randn(2, 96, 7, 9)
    with torch.no_grad():
        assert torch.allclose(block(x), x)  # every residual branch ends in a zero-initialised BN


def _tiny_dataset(root: object, n: int = 6) -> object:
    """data.yaml + a few noise images: enough for recover's BN statistics."""
    import cv2
    import numpy as np

    from engine.classes import CLASSES

    d = root / "ds"  # type: ignore[operator]
    (d / "images" / "train").mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(n):
        cv2.imwrite(str(d / "images" / "train" / f"{i}.jpg"), rng.integers(0, 255, (240, 320, 3), dtype=np.uint8))
    names = "\n".join(f"  {i}: {c}" for i, c in enumerate(CLASSES))
    (d / "data.yaml").write_text(f"path: {d}\ntrain: images/train\nval: images/train\nnames:\n{names}\n")
    return d


def test_recover_rebuilds_a_trainable_checkpoint_that_reproduces_the_onnx_export(tmp_path: object) -> None:
    import numpy as np
    import onnxruntime as ort

    from models.export import export_fp32
    from models.recover import _first, _prototypes, _save, checkpoint_from_onnx

    data = _tiny_dataset(tmp_path)
    torch.manual_seed(1)
    src = build("msyolo", nc=6)
    src.names = {i: f"c{i}" for i in range(6)}
    with torch.no_grad():  # like trained weights: no two tensors equal (the exporter merges equal constants)
        for name, p in src.named_parameters():
            if ".dfl." not in name:
                p.normal_(0, 0.1)
        for m in src.modules():  # non-trivial BatchNorms, so the exporter's folding matters
            if isinstance(m, torch.nn.BatchNorm2d):
                m.weight.uniform_(0.5, 1.5)
                m.bias.normal_(0, 0.1)
                m.running_mean.normal_(0, 0.1)
                m.running_var.uniform_(0.5, 2.0)
    _save(src.eval(), tmp_path / "src.pt")  # type: ignore[operator]
    onnx_path = export_fp32(tmp_path / "src.pt", 320, tmp_path / "src.onnx")  # type: ignore[operator]

    out = checkpoint_from_onnx("msyolo", onnx_path, data / "data.yaml", tmp_path / "rec.pt")  # type: ignore[operator]
    rec = torch.load(out, weights_only=False)["model"].eval()
    x = torch.rand(1, 3, 320, 320)
    with torch.no_grad():
        want_full, got_full = src(x), rec(x)
    want, got = _first(want_full).numpy(), _first(got_full).numpy()
    want_p, got_p = _prototypes(want_full, 320).numpy(), _prototypes(got_full, 320).numpy()
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    onnx_out, onnx_p = sess.run(None, {sess.get_inputs()[0].name: x.numpy()})
    # boxes (pixels), class scores ([0, 1]), mask coefficients, prototypes: each within 1e-3 of its own scale
    for sl in (slice(0, 4), slice(4, 10), slice(10, None)):
        tol = 1e-3 * max(1.0, float(np.abs(want[:, sl]).max()))
        assert np.abs(got[:, sl] - want[:, sl]).max() < tol
        assert np.abs(got[:, sl] - onnx_out[:, sl]).max() < tol
    tol = 1e-3 * max(1.0, float(np.abs(want_p).max()))
    assert np.abs(got_p - want_p).max() < tol and np.abs(got_p - onnx_p).max() < tol
    # Trainable again: BatchNorm layers are back, with statistics near their inputs'.
    bns = [m for m in rec.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert len(bns) == sum(isinstance(m, torch.nn.BatchNorm2d) for m in src.modules())
    assert max(float((m.running_var - 1).abs().max()) for m in bns) > 0.1  # re-estimated, not left at identity


def test_recover_refuses_an_export_of_another_architecture(tmp_path: object) -> None:
    from models.export import export_fp32
    from models.recover import _save, checkpoint_from_onnx

    data = _tiny_dataset(tmp_path)
    other = build("yolov8n-seg", nc=6)
    other.names = {i: f"c{i}" for i in range(6)}
    _save(other.eval(), tmp_path / "v8.pt")  # type: ignore[operator]
    onnx_path = export_fp32(tmp_path / "v8.pt", 320, tmp_path / "v8.onnx")  # type: ignore[operator]
    with pytest.raises(SystemExit, match="not a msyolo export"):
        checkpoint_from_onnx("msyolo", onnx_path, data / "data.yaml", tmp_path / "rec.pt")  # type: ignore[operator]
