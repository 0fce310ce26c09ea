"""MS-YOLO: YOLOv8n-seg with a MobileNetV4-Conv-Small trunk and SHViT attention in the neck's C2f blocks.

Built from the paper's description at its effective ``n`` scale (depth 0.33, width 0.25); see
``models/msyolo.yaml`` for the layer table. The trunk is written out here (conv + BN + ReLU6 and
MobileNetV4 "UIB" blocks) and checked against the shapes in the issue by ``tests/models``; the neck
and head are ultralytics' own ``Conv``/``SPPF``/``Concat``/``Segment`` so that ultralytics' trainer,
losses, augmentations, validator and exporter work unchanged on :class:`MSYOLOSeg`.

Needs torch and ultralytics (the ``train`` extra, AGPL-3.0): nothing in ``engine/`` imports this.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from copy import deepcopy
from pathlib import Path
from typing import Any

import torch
import yaml
from torch import nn
from ultralytics.nn import tasks
from ultralytics.nn.modules import SPPF, C2f, Concat, Conv, Segment
from ultralytics.utils.ops import make_divisible

MODELS_DIR = Path(__file__).resolve().parent
MSYOLO_YAML = MODELS_DIR / "msyolo.yaml"
YOLOV8_SEG_YAML = MODELS_DIR / "yolov8n-seg.yaml"


# --- MobileNetV4-Conv-Small trunk -------------------------------------------------------------------------------


class ConvBN(nn.Module):
    """Conv2d (no bias) + BatchNorm + optional ReLU6, 'same' padding."""

    def __init__(self, c1: int, c2: int, k: int = 1, s: int = 1, groups: int = 1, act: bool = True) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c1, c2, k, s, k // 2, groups=groups, bias=False)
        self.bn = nn.BatchNorm2d(c2)
        self.act: nn.Module = nn.ReLU6(inplace=True) if act else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.bn(self.conv(x)))


class UIB(nn.Module):
    """MobileNetV4 universal inverted bottleneck.

    Optional depthwise ``start`` conv (no activation) before the 1x1 expansion, optional depthwise
    ``mid`` conv after it (carries the stride when present), then a 1x1 projection (no activation).
    ``start=k, mid=0`` is the ConvNext-like block, ``start=0, mid=k`` the classic inverted residual,
    both the "ExtraDW" block. Residual when the stride is 1 and the channels match.
    """

    def __init__(self, c1: int, c2: int, start: int, mid: int, s: int = 1, expand: float = 1.0) -> None:
        super().__init__()
        ce = make_divisible(c1 * expand, 8)
        self.start = ConvBN(c1, c1, start, s if not mid else 1, groups=c1, act=False) if start else nn.Identity()
        self.expand = ConvBN(c1, ce, 1)
        self.mid = ConvBN(ce, ce, mid, s, groups=ce) if mid else nn.Identity()
        self.proj = ConvBN(ce, c2, 1, act=False)
        self.residual = s == 1 and c1 == c2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.proj(self.mid(self.expand(self.start(x))))
        return x + y if self.residual else y


class MNV4Stem(nn.Module):
    """Stem 3x3/2 to 32 channels, then stage 1 (3x3/2, 1x1): stride 4, 32 channels."""

    def __init__(self, c1: int, c2: int = 32) -> None:
        super().__init__()
        self.m = nn.Sequential(ConvBN(c1, 32, 3, 2), ConvBN(32, 32, 3, 2), ConvBN(32, c2, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.m(x)


class MNV4Stage2(nn.Module):
    """Stage 2: 3x3/2 32->96, 1x1 96->64 (stride 8, 64 channels)."""

    def __init__(self, c1: int, c2: int = 64) -> None:
        super().__init__()
        self.m = nn.Sequential(ConvBN(c1, 96, 3, 2), ConvBN(96, c2, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.m(x)


class MNV4Stage3(nn.Module):
    """Stage 3 (stride 16, 96 ch): UIB(5, 5, /2, x3) 64->96, four UIB(0, 3, x2), UIB(3, 0, x4)."""

    def __init__(self, c1: int, c2: int = 96) -> None:
        super().__init__()
        blocks = [UIB(c1, c2, 5, 5, 2, 3.0)] + [UIB(c2, c2, 0, 3, 1, 2.0) for _ in range(4)]
        self.m = nn.Sequential(*blocks, UIB(c2, c2, 3, 0, 1, 4.0))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.m(x)


class MNV4Stage4(nn.Module):
    """Stage 4 (stride 32, 128 ch): UIB(3,3,/2,x6) 96->128, UIB(5,5,x4), UIB(0,5,x4), UIB(0,5,x3), 2x UIB(0,3,x4).

    The paper's unused final 1x1 960->1280 head is left out.
    """

    def __init__(self, c1: int, c2: int = 128) -> None:
        super().__init__()
        self.m = nn.Sequential(
            UIB(c1, c2, 3, 3, 2, 6.0),
            UIB(c2, c2, 5, 5, 1, 4.0),
            UIB(c2, c2, 0, 5, 1, 4.0),
            UIB(c2, c2, 0, 5, 1, 3.0),
            UIB(c2, c2, 0, 3, 1, 4.0),
            UIB(c2, c2, 0, 3, 1, 4.0),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.m(x)


# --- SHViT block and C2f_SHViT -----------------------------------------------------------------------------------


class Conv2dBN(nn.Sequential):
    """Conv2d (no bias) + BatchNorm; ``bn_weight_init=0`` makes a residual branch start as zero."""

    def __init__(self, c1: int, c2: int, k: int = 1, groups: int = 1, bn_weight_init: float = 1.0) -> None:
        super().__init__(nn.Conv2d(c1, c2, k, 1, k // 2, groups=groups, bias=False), nn.BatchNorm2d(c2))
        nn.init.constant_(self[1].weight, bn_weight_init)
        nn.init.zeros_(self[1].bias)


class SHSA(nn.Module):
    """Single-head self-attention on the first ``pdim`` channels (SHViT); the other channels pass untouched.

    GroupNorm(1) on the attended part, one 1x1 conv+BN gives q, k (``qk_dim`` each) and v (``pdim``),
    ``softmax(q^T k / sqrt(qk_dim))`` over all positions, concat with the untouched channels, SiLU,
    1x1 conv+BN (zero-initialised BN: the residual branch starts as identity).
    """

    def __init__(self, dim: int, qk_dim: int = 16, pdim: int = 64) -> None:
        super().__init__()
        self.dim, self.qk_dim, self.pdim = dim, qk_dim, pdim
        self.scale = qk_dim**-0.5
        self.pre_norm = nn.GroupNorm(1, pdim)
        self.qkv = Conv2dBN(pdim, 2 * qk_dim + pdim)
        self.proj = nn.Sequential(nn.SiLU(), Conv2dBN(dim, dim, bn_weight_init=0.0))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, _, h, w = x.shape
        x1, x2 = torch.split(x, [self.pdim, self.dim - self.pdim], dim=1)
        q, k, v = self.qkv(self.pre_norm(x1)).split([self.qk_dim, self.qk_dim, self.pdim], dim=1)
        q, k, v = q.flatten(2), k.flatten(2), v.flatten(2)
        attn = ((q.transpose(-1, -2) @ k) * self.scale).softmax(dim=-1)  # (b, N, N)
        x1 = (v @ attn.transpose(-1, -2)).reshape(b, self.pdim, h, w)
        return self.proj(torch.cat([x1, x2], dim=1))


class Residual(nn.Module):
    def __init__(self, m: nn.Module) -> None:
        super().__init__()
        self.m = m

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.m(x)


class SHViTBlock(nn.Module):
    """Residual 3x3 depthwise conv+BN, residual SHSA, residual FFN (1x1 to 2*dim, ReLU, 1x1 back)."""

    def __init__(self, dim: int, qk_dim: int = 16, pdim: int = 64) -> None:
        super().__init__()
        pdim = min(pdim, dim)
        self.conv = Residual(Conv2dBN(dim, dim, 3, groups=dim, bn_weight_init=0.0))
        self.mixer = Residual(SHSA(dim, qk_dim, pdim))
        ffn = nn.Sequential(Conv2dBN(dim, 2 * dim), nn.ReLU(), Conv2dBN(2 * dim, dim, bn_weight_init=0.0))
        self.ffn = Residual(ffn)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.ffn(self.mixer(self.conv(x)))


class C2f_SHViT(C2f):  # noqa: N801 (the paper's name)
    """C2f whose bottlenecks are SHViT blocks."""

    def __init__(self, c1: int, c2: int, n: int = 1, shortcut: bool = False, g: int = 1, e: float = 0.5) -> None:
        super().__init__(c1, c2, n, shortcut, g, e)
        self.m = nn.ModuleList(SHViTBlock(self.c) for _ in range(n))


# --- the model, buildable from the yaml by ultralytics --------------------------------------------------------------

TRUNK = {"MNV4Stem": MNV4Stem, "MNV4Stage2": MNV4Stage2, "MNV4Stage3": MNV4Stage3, "MNV4Stage4": MNV4Stage4}
WIDTH_SCALED = {"Conv": Conv, "SPPF": SPPF, "C2f": C2f, "C2f_SHViT": C2f_SHViT}
REPEATED = {"C2f", "C2f_SHViT"}


def parse_msyolo(d: dict[str, Any], ch: int, verbose: bool = True) -> tuple[nn.Sequential, list[int]]:
    """Build the layer list from the yaml dict (the subset of ultralytics' ``parse_model`` MS-YOLO uses).

    Trunk modules take their output channels literally (the MobileNetV4 widths are fixed); the neck's
    ``Conv``/``SPPF``/``C2f*`` scale by ``width_multiple`` and repeats by ``depth_multiple`` exactly as
    ultralytics scales YOLOv8.
    """
    depth, width = float(d.get("depth_multiple", 1.0)), float(d.get("width_multiple", 1.0))
    nc = int(d["nc"])
    chs: list[int] = [ch]
    layers: list[nn.Module] = []
    save: list[int] = []
    for i, (f, n, name, args) in enumerate(d["backbone"] + d["head"]):
        args = list(args)
        n = max(round(n * depth), 1) if n > 1 else n
        if name in TRUNK:
            c2 = int(args[0])
            m: nn.Module = TRUNK[name](chs[f], c2)
        elif name in WIDTH_SCALED:
            c2 = make_divisible(args[0] * width, 8)
            extra = [n, *args[1:]] if name in REPEATED else args[1:]
            m = WIDTH_SCALED[name](chs[f], c2, *extra)
            if name == "SPPF":  # YOLOv8's SPPF activates cv1 (ultralytics' legacy-yaml rule)
                m.cv1.act = Conv.default_act
        elif name == "nn.Upsample":
            c2, m = chs[f], nn.Upsample(*[None if a == "None" else a for a in args])
        elif name == "Concat":
            c2, m = sum(chs[x] for x in f), Concat(*args)
        elif name == "Segment":
            nm, npr = int(args[1]), make_divisible(args[2] * width, 8)
            # YOLOv8's head (plain 3x3 convs in the class branch), as ultralytics' parser sets for v8 yamls;
            # it must be set before construction: Detect.legacy is a class attribute read in __init__.
            Segment.legacy = True
            m = Segment(nc, nm, npr, int(d.get("reg_max", 16)), False, [chs[x] for x in f])
            c2 = 0
        else:
            raise ValueError(f"msyolo.yaml layer {i}: unknown module {name!r}")
        m.np = sum(p.numel() for p in m.parameters())  # type: ignore[assignment]
        m.i, m.f, m.type = i, f, name  # type: ignore[assignment]
        if verbose:
            print(f"{i:>3}{f!s:>14}{n:>3}{m.np:10.0f}  {name:<12}{args!s}")
        save.extend(x % i for x in ([f] if isinstance(f, int) else f) if x != -1)
        layers.append(m)
        if i == 0:
            chs = []
        chs.append(c2)
    return nn.Sequential(*layers), sorted(save)


@contextlib.contextmanager
def _msyolo_parser() -> Iterator[None]:
    original = tasks.parse_model
    tasks.parse_model = parse_msyolo
    try:
        yield
    finally:
        tasks.parse_model = original


def load_yaml(path: Path) -> dict[str, Any]:
    data: dict[str, Any] = yaml.safe_load(path.read_text())
    return data


class MSYOLOSeg(tasks.SegmentationModel):
    """Ultralytics SegmentationModel whose layers come from ``msyolo.yaml`` (MobileNetV4 + C2f_SHViT)."""

    def __init__(self, cfg: str | Path | dict[str, Any] = MSYOLO_YAML, ch: int = 3, nc: int | None = None,
                 verbose: bool = True) -> None:
        d = deepcopy(cfg) if isinstance(cfg, dict) else load_yaml(Path(cfg))
        with _msyolo_parser():
            super().__init__(d, ch=ch, nc=nc, verbose=verbose)


def build(arch: str, nc: int = 6, verbose: bool = False) -> tasks.SegmentationModel:
    """``msyolo`` or ``yolov8n-seg`` with ``nc`` classes, freshly initialised."""
    if arch == "msyolo":
        return MSYOLOSeg(MSYOLO_YAML, nc=nc, verbose=verbose)
    if arch == "yolov8n-seg":
        return tasks.SegmentationModel(load_yaml(YOLOV8_SEG_YAML), nc=nc, verbose=verbose)
    raise ValueError(f"unknown arch {arch!r}; choose msyolo or yolov8n-seg")
