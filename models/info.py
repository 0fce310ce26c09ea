"""Parameters and GFLOPs of MS-YOLO and YOLOv8n-seg, counted from the built models (training venv).

    PYTHONPATH=. .venv-train/bin/python -m models.info [--json PATH]

FLOPs at 640 and 320 (FLOPs = 2 x multiply-accumulates, as ultralytics reports "GFLOPs"), three ways:

- ``conv``: convolutions only (torch's ``FlopCounterMode``, ``aten.convolution``): what thop counted
  before it learnt matrix products, and how papers of the time counted;
- ``conv_matmul``: convolutions plus every matrix product (the SHViT attention's ``q^T k`` and
  ``v attn^T``, quadratic in the number of positions);
- ``thop``: what ultralytics prints (ultralytics-thop 2.x, stride-aware extrapolation; it now counts the
  attention products too, plus BN and other small ops).

Parameters are counted unfused (BN separate) and fused (BN folded into the convolution, as ultralytics'
"fused" summary after training).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from pathlib import Path
from typing import Any

PAPER = {"msyolo": {"params_m": 2.876, "gflops_640": 8.2}, "yolov8n-seg": {"params_m": 3.259, "gflops_640": 12.1}}
PARTS = {"msyolo": {"trunk": range(0, 4), "neck": range(4, 17), "head": range(17, 18)},
         "yolov8n-seg": {"trunk": range(0, 9), "neck": range(9, 22), "head": range(22, 23)}}


def _gflops_thop(model: Any, imgsz: int) -> float:
    from ultralytics.utils.torch_utils import get_flops

    return float(get_flops(model, imgsz))


def _gflops_torch(model: Any, imgsz: int) -> tuple[float, float]:
    """(convolution-only, convolution + matrix product) GFLOPs of one forward pass."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    m = model.eval()
    x = torch.zeros(1, 3, imgsz, imgsz)
    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        m(x)
    ops = {str(k): float(v) for k, v in fc.get_flop_counts()["Global"].items()}
    conv = ops.get("aten.convolution", 0.0)
    return conv / 1e9, float(fc.get_total_flops()) / 1e9


def _fused_params(model: Any) -> int:
    """Parameters once every BatchNorm2d is folded into its convolution (2c BN parameters become c biases)."""
    from torch import nn

    bn = sum(m.num_features for m in model.modules() if isinstance(m, nn.BatchNorm2d))
    return int(sum(p.numel() for p in model.parameters()) - bn)


def count(arch: str) -> dict[str, Any]:
    from models.msyolo import build

    model = build(arch, nc=6)
    params = sum(p.numel() for p in model.parameters())
    parts = {k: sum(p.numel() for i in r for p in model.model[i].parameters()) for k, r in PARTS[arch].items()}
    fused = _fused_params(model)
    out: dict[str, Any] = {"params": params, "params_m": round(params / 1e6, 3), "params_fused": fused,
                           "params_fused_m": round(fused / 1e6, 3), "params_by_part": parts}
    for s in (640, 320):
        conv, conv_matmul = _gflops_torch(model, s)
        out[f"gflops_conv_{s}"] = round(conv, 2)
        out[f"gflops_conv_matmul_{s}"] = round(conv_matmul, 2)
        out[f"gflops_thop_{s}"] = round(_gflops_thop(model, s), 2)
    out["paper"] = PAPER[arch]
    out["params_vs_paper"] = round(params / 1e6 - PAPER[arch]["params_m"], 3)
    out["gflops_conv_640_vs_paper"] = round(out["gflops_conv_640"] - PAPER[arch]["gflops_640"], 2)
    return out


def unused_trunk_head() -> dict[str, float]:
    """The MobileNetV4 layers after the 128-ch stage that the paper builds but does not feed to the neck.

    1x1 128->960 + BN + ReLU6 on the stride-32 map, then the 1x1 960->1280 "head" (bias, no BN, as timm's
    ``conv_head``); parameters (fused) and convolution GFLOPs at 640 (a 20 x 20 map).
    """
    params = (128 * 960 + 960) + (960 * 1280 + 1280)
    gflops_640 = 2 * 20 * 20 * (128 * 960 + 960 * 1280) / 1e9
    return {"params": params, "gflops_640": round(gflops_640, 3)}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", dest="json_path", default=None, metavar="PATH",
                   help="write the counts as JSON to PATH (-: to stdout, the table to stderr)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="semmap model info", description=__doc__.split("\n")[0])
    add_arguments(p)
    a = p.parse_args(argv)
    result = {arch: count(arch) for arch in ("msyolo", "yolov8n-seg")}
    result["notes"] = {"unused_mobilenetv4_layers": unused_trunk_head()}
    # --json -: the JSON alone on stdout, the table on stderr
    with contextlib.redirect_stdout(sys.stderr) if a.json_path == "-" else contextlib.nullcontext():
        print(f"{'model':<12} {'params':>8} {'fused':>8} {'paper':>7}   GFLOPs@640 conv / +matmul / thop  paper"
              "   @320 conv / +matmul / thop")
        for arch in ("msyolo", "yolov8n-seg"):
            r = result[arch]
            g = [r[f"gflops_{k}_{s}"] for s in (640, 320) for k in ("conv", "conv_matmul", "thop")]
            print(f"{arch:<12} {r['params_m']:7.3f}M {r['params_fused_m']:7.3f}M {r['paper']['params_m']:6.3f}M   "
                  f"{g[0]:10.2f} / {g[1]:7.2f} / {g[2]:5.2f}  {r['paper']['gflops_640']:5.1f}   "
                  f"{g[3]:9.2f} / {g[4]:7.2f} / {g[5]:5.2f}")
            print(f"{'':<12} parameters by part: {r['params_by_part']}")
        u = result["notes"]["unused_mobilenetv4_layers"]
        m = result["msyolo"]
        with_params = (m["params_fused"] + u["params"]) / 1e6
        with_gflops = m["gflops_conv_640"] + u["gflops_640"]
        print(f"MobileNetV4 layers after the 128-ch stage (1x1 128->960, 1x1 960->1280), left out as the issue says: "
              f"{u['params'] / 1e6:.3f} M parameters, {u['gflops_640']:.2f} GFLOPs at 640; with them MS-YOLO would "
              f"be {with_params:.3f} M (fused) and {with_gflops:.2f} conv GFLOPs "
              f"(paper: {m['paper']['params_m']} M / {m['paper']['gflops_640']} G)")
    if a.json_path == "-":
        print(json.dumps(result, indent=2))
    elif a.json_path:
        Path(a.json_path).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
