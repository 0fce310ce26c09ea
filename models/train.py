"""Train MS-YOLO or the YOLOv8n-seg baseline with ultralytics' trainer (run in the training venv).

    PYTHONPATH=. .venv-train/bin/python -m models.train --arch msyolo --data out/dataset --imgsz 320 --epochs 30

Writes ``<project>/<name>/`` (ultralytics layout: ``weights/best.pt``, ``results.csv``, plots) and a
``curves.png`` of the loss and mAP curves. The recipe is ultralytics' defaults (SGD/AdamW auto, mosaic,
HSV jitter, scale/translate crops, left-right flips) plus the paper's augmentations: brightness (``hsv_v``),
random crop (``scale`` + ``translate``), rotation (``degrees``) and mirror flip (``fliplr``).
"""

from __future__ import annotations

import argparse
import csv
import os
from pathlib import Path
from typing import Any

# The paper's augmentations on top of the trainer's defaults (see the module docstring and the model card).
PAPER_AUGMENT: dict[str, float] = {
    "hsv_v": 0.4,  # brightness
    "scale": 0.5,  # random crop / zoom
    "translate": 0.1,
    "degrees": 15.0,  # rotation: +-15 degrees (arbitrary angle in that range; upright scenes)
    "fliplr": 0.5,  # mirror flip
}


def read_results_csv(path: Path) -> dict[str, list[Any]]:
    """``results.csv`` as {column: values} (ints, floats), what ultralytics' trainer reads it as with polars."""
    try:
        with path.open(newline="") as f:
            rows = list(csv.reader(f))
    except OSError:
        return {}
    if not rows:
        return {}

    def value(v: str) -> Any:
        for kind in (int, float):
            try:
                return kind(v)
            except ValueError:
                pass
        return v

    return {k: [value(r[i]) for r in rows[1:] if i < len(r)] for i, k in enumerate(rows[0])}


def make_trainer(arch: str, overrides: dict[str, Any]) -> Any:
    from ultralytics.models.yolo.segment import SegmentationTrainer

    from models.msyolo import MSYOLO_YAML, YOLOV8_SEG_YAML, MSYOLOSeg

    class Trainer(SegmentationTrainer):  # type: ignore[misc]
        # ultralytics reads results.csv back with polars at every checkpoint, and polars is its one 52 MB
        # dependency: the csv module does the same, so a machine without polars (a GPU box that takes only
        # carried wheels) trains too. (With --no-plots nothing else imports polars.)
        def read_results_csv(self) -> dict[str, list[Any]]:
            return read_results_csv(Path(self.csv))

    class MSYOLOTrainer(Trainer):
        def get_model(self, cfg: Any = None, weights: Any = None, verbose: bool = True) -> Any:
            model = self.set_model_names_for_load(MSYOLOSeg(MSYOLO_YAML, nc=self.data["nc"], verbose=verbose))
            if weights:
                model.load(weights)
            return model

    if arch == "msyolo":
        return MSYOLOTrainer(overrides={"model": str(MSYOLO_YAML), **overrides})
    if arch == "yolov8n-seg":
        return Trainer(overrides={"model": str(YOLOV8_SEG_YAML), **overrides})
    raise SystemExit(f"unknown --arch {arch!r}; choose msyolo or yolov8n-seg")


def plot_curves(results_csv: Path, out_png: Path) -> None:
    """Losses and mAP50 / mAP50-95 (box and mask) per epoch from ultralytics' results.csv."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with results_csv.open() as f:
        rows = [{k.strip(): float(v) for k, v in r.items()} for r in csv.DictReader(f)]
    if not rows:
        return
    ep = [r["epoch"] for r in rows]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    for key in ("train/box_loss", "train/seg_loss", "train/cls_loss", "val/box_loss", "val/seg_loss", "val/cls_loss"):
        if key in rows[0]:
            axes[0].plot(ep, [r[key] for r in rows], label=key)
    axes[0].set_title("loss")
    for key in ("metrics/mAP50(B)", "metrics/mAP50(M)", "metrics/mAP50-95(B)", "metrics/mAP50-95(M)"):
        if key in rows[0]:
            axes[1].plot(ep, [r[key] for r in rows], label=key)
    axes[1].set_title("validation mAP (unseen buildings)")
    for key in ("metrics/precision(M)", "metrics/recall(M)"):
        if key in rows[0]:
            axes[2].plot(ep, [r[key] for r in rows], label=key)
    axes[2].set_title("mask precision / recall")
    for ax in axes:
        ax.set_xlabel("epoch")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_png, dpi=90)
    plt.close(fig)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--arch", choices=["msyolo", "yolov8n-seg"], default="msyolo")
    p.add_argument("--data", required=True, help="dataset folder holding data.yaml (semmap sim dataset)")
    p.add_argument("--imgsz", type=int, default=320)
    p.add_argument("--epochs", type=int, default=30)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    p.add_argument("--device", default="cpu", help="cpu, or a CUDA device index such as 0 (see models/train_gpu.sh)")
    p.add_argument("--amp", action="store_true",
                   help="mixed precision on CUDA (ultralytics' AMP check downloads a model: leave off when offline)")
    p.add_argument("--plots", action=argparse.BooleanOptionalAction, default=True,
                   help="ultralytics' label and result plots (--no-plots: needs neither polars nor fonts)")
    p.add_argument("--project", default="runs/train")
    p.add_argument("--name", default=None, help="run folder name (default: the arch)")
    p.add_argument("--close-mosaic", type=int, default=3)
    p.add_argument("--patience", type=int, default=100)
    p.add_argument("--fraction", type=float, default=1.0, help="share of the training images to use (smoke runs)")
    p.add_argument("--val", action=argparse.BooleanOptionalAction, default=True,
                   help="validate every epoch (--no-val: only after the last)")
    p.add_argument("--time", type=float, default=None,
                   help="train for this many hours instead of --epochs (the schedule and close-mosaic fit the budget)")
    p.add_argument("--cache", choices=["none", "ram", "disk"], default="ram",
                   help="cache decoded images (ram: fastest on a small CPU machine)")
    p.add_argument("--init", default=None,
                   help="start from these weights: a .pt checkpoint, or a semmap .onnx (via models.recover)")
    p.add_argument("--warmup-epochs", type=float, default=None,
                   help="learning-rate warm-up, in epochs (ultralytics keeps the last epoch out of it); default 1 "
                        "with --init, else ultralytics' 3. Shorten it for a run of only one or two epochs")


def warmup_overrides(init: bool, warmup_epochs: float | None) -> dict[str, float]:
    """The trainer's warm-up settings: from trained weights (``init``) a short warm-up from zero for every group
    (ultralytics' bias warm-up, lr 0.1, is for random weights), 1 epoch unless ``warmup_epochs`` says otherwise;
    from scratch ultralytics' own (3 epochs) unless ``warmup_epochs`` is given."""
    if warmup_epochs is not None and warmup_epochs < 0:
        raise SystemExit("semmap: error: --warmup-epochs must be 0 or more")
    out: dict[str, float] = {}
    if init:
        out["warmup_epochs"] = 1.0 if warmup_epochs is None else warmup_epochs
        out["warmup_bias_lr"] = 0.0
    elif warmup_epochs is not None:
        out["warmup_epochs"] = warmup_epochs
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="semmap model train", description=__doc__.split("\n")[0])
    add_arguments(p)
    a = p.parse_args(argv)
    data_yaml = Path(a.data) / "data.yaml" if Path(a.data).is_dir() else Path(a.data)
    if not data_yaml.exists():
        raise SystemExit(f"semmap: error: no data.yaml at {data_yaml}")

    import torch

    torch.set_num_threads(a.threads)
    os.environ.setdefault("OMP_NUM_THREADS", str(a.threads))
    name = a.name or a.arch
    overrides: dict[str, Any] = {
        "data": str(data_yaml.resolve()),
        "imgsz": a.imgsz,
        "epochs": a.epochs,
        "batch": a.batch,
        "workers": a.workers,
        "device": a.device,
        "project": str(Path(a.project).resolve()),
        "name": name,
        "exist_ok": True,
        "pretrained": False,
        "amp": a.amp,
        "plots": a.plots,
        "val": a.val,
        "close_mosaic": a.close_mosaic,
        "patience": a.patience,
        "fraction": a.fraction,
        "cache": False if a.cache == "none" else a.cache,
        "seed": 0,
        "deterministic": False,
        **PAPER_AUGMENT,
    }
    if a.time is not None:
        if a.time <= 0:
            raise SystemExit("semmap: error: --time must be positive (hours)")
        overrides["time"] = a.time
    if a.init is not None:
        init = Path(a.init)
        if not init.exists():
            raise SystemExit(f"semmap: error: --init {init} does not exist")
        if init.suffix == ".onnx":
            from models.recover import checkpoint_from_onnx

            init = checkpoint_from_onnx(a.arch, init, data_yaml, Path(a.project) / f"{name}-init.pt")
        overrides["pretrained"] = str(init.resolve())
    overrides.update(warmup_overrides(a.init is not None, a.warmup_epochs))
    # ultralytics resets torch to NUM_THREADS = cpu_count - 1 when it selects the CPU (1 thread on 2 cores).
    import ultralytics.utils.torch_utils as torch_utils

    torch_utils.NUM_THREADS = a.threads
    trainer = make_trainer(a.arch, overrides)
    trainer.train()
    save_dir = Path(trainer.save_dir)
    if (save_dir / "results.csv").exists():
        plot_curves(save_dir / "results.csv", save_dir / "curves.png")
    print(f"trained {a.arch}: {save_dir / 'weights' / 'best.pt'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
