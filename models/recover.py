"""Recover a trainable checkpoint from a semmap ONNX export (training venv: torch, ultralytics, onnx).

    PYTHONPATH=. .venv-train/bin/python -m models.recover --arch msyolo --onnx models/weights/msyolo-320.onnx \\
        --data out/dataset --out runs/train/msyolo-init.pt

Continue training from the shipped weights when the ultralytics checkpoint is gone (``runs/`` is not
committed; the ONNX files are). The exporter folds every BatchNorm into its convolution, so the ONNX file
holds ``W' = W * s`` and ``b' = beta - mean * s``. To find which initializer is which parameter, a copy of
the architecture with unique random weights and *identity* BatchNorms (scale 1, mean 0, var 1 - eps: the
fold leaves ``W`` and ``beta`` unchanged) is exported by the same code path, and every initializer is matched
by value. The trained values then go back into the network as conv weight ``W'`` and BN shift ``b'``; each
BN's statistics are re-estimated on training images (mean / var of its input, with scale and shift chosen so
that the eval-mode output is unchanged), so that train-mode batch statistics start near the exported network.
The result reproduces the ONNX outputs (checked here against onnxruntime on a training image).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path
from typing import Any

import numpy as np


def _classes(data_yaml: Path) -> list[str]:
    import yaml

    names = yaml.safe_load(data_yaml.read_text())["names"]
    return [str(names[k]) for k in sorted(names)] if isinstance(names, dict) else [str(n) for n in names]


def _save(model: Any, path: Path) -> None:
    import torch

    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"model": model, "train_args": {}, "epoch": -1}, path)


def _images(data_dir: Path, imgsz: int, n: int) -> Any:
    import cv2
    import torch

    from engine.detect.onnx_detector import letterbox

    folder = data_dir / "images" / "train"
    every = sorted(p for p in folder.glob("*") if p.suffix.lower() in {".jpg", ".jpeg", ".png", ".bmp"})
    paths = every[:: max(1, len(every) // n)][:n]
    if not paths:
        raise SystemExit(f"semmap: error: no training images (jpg, png, bmp) under {folder}")
    xs = []
    for p in paths:
        boxed, _ = letterbox(cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB), imgsz)
        xs.append(boxed.transpose(2, 0, 1).astype(np.float32) / 255.0)
    return torch.from_numpy(np.stack(xs))


def checkpoint_from_onnx(arch: str, onnx_path: Path, data_yaml: Path, out: Path, n_calib: int = 64) -> Path:
    import onnx
    import onnxruntime as ort
    import torch
    from onnx import numpy_helper

    from models.export import export_fp32, last_axis_dfl
    from models.msyolo import build

    data_dir = data_yaml.parent if data_yaml.is_file() else data_yaml
    data_yaml = data_dir / "data.yaml"
    classes = _classes(data_yaml)
    trained = onnx.load(str(onnx_path))
    last_axis_dfl(trained)  # files exported before the DFL rewrite: compare like with like (export_fp32 rewrites)
    meta = {p.key: p.value for p in trained.metadata_props}
    imgsz = int(meta.get("semmap_imgsz", "320"))
    if meta.get("semmap_precision", "fp32") != "fp32":
        raise SystemExit(f"semmap: error: {onnx_path} is {meta['semmap_precision']}; recover from the FP32 file")

    torch.manual_seed(0)
    model = build(arch, nc=len(classes))
    model.names = dict(enumerate(classes))
    bns = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    with torch.no_grad():
        for p in model.parameters():
            p.copy_(torch.randn_like(p) * 0.1)
        for bn in bns:
            bn.weight.fill_(1.0)
            bn.running_mean.zero_()
            bn.running_var.fill_(1.0 - bn.eps)
    # DFL's fixed arange conv must stay as built (it is a constant, not learnt).
    dfl = [m for m in model.modules() if type(m).__name__ == "DFL"]
    with torch.no_grad():
        for m in dfl:
            m.conv.weight.copy_(torch.arange(m.c1, dtype=torch.float).view(1, m.c1, 1, 1))

    candidates: dict[int, list[tuple[str, torch.Tensor]]] = {}
    for name, p in model.named_parameters():
        if not (name.endswith(".weight") and _is_bn(model, name)):  # BN scales are all 1 here: not matchable
            candidates.setdefault(p.numel(), []).append((name, p.detach().flatten().clone()))

    with tempfile.TemporaryDirectory() as tmp:
        ckpt = Path(tmp) / "probe.pt"
        _save(model, ckpt)
        probe = onnx.load(str(export_fp32(ckpt, imgsz, Path(tmp) / "probe.onnx")))
    probe_inits = {i.name: numpy_helper.to_array(i) for i in probe.graph.initializer}
    trained_inits = {i.name: numpy_helper.to_array(i) for i in trained.graph.initializer}
    if {k: v.shape for k, v in probe_inits.items()} != {k: v.shape for k, v in trained_inits.items()}:
        raise SystemExit(f"semmap: error: {onnx_path} is not a {arch} export with {len(classes)} classes made by "
                         "this torch/ultralytics (its initializers' names or shapes differ from a fresh export's)")

    mapping: dict[str, str] = {}
    for iname, arr in probe_inits.items():
        flat = torch.from_numpy(arr.astype(np.float32).ravel())
        hits = [n for n, t in candidates.get(flat.numel(), []) if torch.allclose(t, flat, atol=1e-5, rtol=1e-4)]
        if len(hits) == 1:
            mapping[iname] = hits[0]
        elif len(hits) > 1:
            raise SystemExit(f"semmap: error: initializer {iname} matches several parameters: {hits}")
        elif not np.allclose(arr, trained_inits[iname]):
            raise SystemExit(f"semmap: error: initializer {iname} {arr.shape} matched no parameter but differs "
                             "between the two exports")
    params = dict(model.named_parameters())
    with torch.no_grad():
        for iname, pname in mapping.items():
            params[pname].copy_(torch.from_numpy(trained_inits[iname].astype(np.float32)).view_as(params[pname]))
    learnt = {n for n, p in model.named_parameters() if p.requires_grad} - {
        n for n, p in model.named_parameters() if _is_bn(model, n) and n.endswith("weight")}
    missing = sorted(learnt - set(mapping.values()))
    if missing:
        raise SystemExit(f"semmap: error: no initializer found for {missing[:5]} ({len(missing)} parameters)")

    # Re-estimate BN statistics; the eval-mode function is unchanged (y = x + b').
    x = _images(data_dir, imgsz, n_calib)
    stats: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}

    def hook(mod: torch.nn.Module, inp: tuple[torch.Tensor, ...], _out: torch.Tensor) -> None:
        t = inp[0].detach()
        stats[id(mod)] = (t.mean(dim=(0, 2, 3)), t.var(dim=(0, 2, 3), unbiased=False))

    model.eval()
    handles = [bn.register_forward_hook(hook) for bn in bns]
    with torch.no_grad():
        ref = _first(model(x[:4])).clone()
        model(x)
    for h in handles:
        h.remove()
    with torch.no_grad():
        for bn in bns:
            mu, var = stats[id(bn)]
            shift = bn.bias.clone()
            bn.running_mean.copy_(mu)
            bn.running_var.copy_(var)
            bn.weight.copy_(torch.sqrt(var + bn.eps))
            bn.bias.copy_(shift + mu)
        full = model(x[:4])
        after = _first(full)
        proto = _prototypes(full, imgsz)
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    onnx_det, onnx_proto = sess.run(None, {sess.get_inputs()[0].name: x[:1].numpy()})
    nc = len(classes)
    got = after[:1].numpy()
    # Each part against its own scale: boxes are pixels, class scores in [0, 1], coefficients and prototypes free.
    parts = {
        "boxes": (onnx_det[:, :4], got[:, :4]),
        "class scores": (onnx_det[:, 4 : 4 + nc], got[:, 4 : 4 + nc]),
        "mask coefficients": (onnx_det[:, 4 + nc :], got[:, 4 + nc :]),
        "prototypes": (onnx_proto, proto[:1].numpy()),
    }
    errs = {k: (float(np.abs(a - b).max()), float(np.abs(a).max())) for k, (a, b) in parts.items()}
    err_restat = float((ref - after).abs().max())
    print(f"recovered {len(mapping)} initializers -> {len(set(mapping.values()))} parameters; max |torch - onnx|: "
          + ", ".join(f"{k} {e:.1e} (of {m:.2g})" for k, (e, m) in errs.items())
          + f"; BN re-estimation changed outputs by {err_restat:.1e}")
    bad = [k for k, (e, m) in errs.items() if e > 1e-3 * max(1.0, m)]
    if bad:
        raise SystemExit(f"semmap: error: the recovered network does not reproduce {onnx_path}: {', '.join(bad)} "
                         "differ")
    model.train()
    _save(model, out)
    return out


def _prototypes(out: Any, imgsz: int) -> Any:
    """The mask prototypes (batch, nm, S/4, S/4) somewhere in the model's nested eval output."""
    import torch

    stack = [out]
    while stack:
        o = stack.pop()
        if isinstance(o, torch.Tensor) and o.ndim == 4 and o.shape[-1] == imgsz // 4:
            return o
        if isinstance(o, (tuple, list)):
            stack.extend(o)
        elif isinstance(o, dict):
            stack.extend(o.values())
    raise SystemExit("semmap: error: no mask prototypes in the model's output")


def _first(out: Any) -> Any:
    """The detection tensor (batch, 4 + nc + 32, anchors) from the model's nested eval output."""
    while isinstance(out, (tuple, list)):
        out = out[0]
    if isinstance(out, dict):
        raise SystemExit(f"semmap: error: unexpected model output keys {sorted(out)}")
    return out


def _is_bn(model: Any, pname: str) -> bool:
    import torch

    mod_name = pname.rsplit(".", 1)[0]
    return isinstance(model.get_submodule(mod_name), torch.nn.BatchNorm2d)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m models.recover", description=__doc__.split("\n")[0])
    p.add_argument("--arch", choices=["msyolo", "yolov8n-seg"], default="msyolo")
    p.add_argument("--onnx", required=True, help="FP32 ONNX written by semmap model export")
    p.add_argument("--data", required=True, help="dataset folder (classes; training images for BN statistics)")
    p.add_argument("--out", required=True, help="checkpoint to write (.pt)")
    a = p.parse_args(argv)
    data = Path(a.data)
    out = checkpoint_from_onnx(a.arch, Path(a.onnx), data if data.is_file() else data / "data.yaml", Path(a.out))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
