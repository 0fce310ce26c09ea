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
