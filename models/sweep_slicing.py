"""Choose sliced-inference settings: semmap's mask AP50 (``models.evaluate.evaluate_by_size``) per setting.

    .venv/bin/python -m models.sweep_slicing --weights models/weights/msyolo-320.onnx --data out/dataset-tune \
        --json out/sweep-slicing.json

Runs the detector once without slicing, then once per ``GRIDxTILE/MAX_SIDE`` setting (``--settings``), on one
dataset split, and prints mask AP50 overall and per object size, best first. Choose on buildings you do not
report on (the shipped defaults were chosen on ``semmap sim dataset --out out/dataset-tune --images 350
--val-fraction 0.86 --images-per-building 50 --first-seed 9000``: 301 frames of buildings 9001-9007) and report on
the validation set. Needs only the runtime environment (no torch).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path
from typing import Any

DEFAULT_SETTINGS = ("2x0.6/96", "2x0.6/128", "2x0.6/160", "2x0.7/96", "3x0.5/96", "3x0.5/128")


def parse_setting(text: str) -> Any:
    """``GRIDxTILE/MAX_SIDE`` (``2x0.6/160``) or ``GRIDxTILE`` (the default max side) -> Slicing."""
    from engine.detect.slicing import Slicing
    from engine.errors import InputError

    m = re.fullmatch(r"(\d+x\d*\.?\d+)(?:/(\d+(?:\.\d+)?))?", text.strip())
    if not m:
        raise InputError(f"expected GRIDxTILE[/MAX_SIDE] such as 2x0.6/160, got {text!r}")
    base = Slicing.parse(m.group(1))
    assert base is not None
    return base if m.group(2) is None else Slicing(grid=base.grid, tile=base.tile, max_side=float(m.group(2)))


def _line(r: dict[str, Any]) -> str:
    """all / small / medium / large mask AP50 ('-' for a size with no objects)."""
    def ap(k: str) -> str:
        v = r["mask_ap50"][k]["mAP50"]
        return "-" if v is None else f"{v:.4f}"

    return f"all {ap('all')}  small {ap('small')}  medium {ap('medium')}  large {ap('large')}"


def main(argv: list[str] | None = None) -> int:
    from engine.errors import InputError
    from models.evaluate import evaluate_by_size

    p = argparse.ArgumentParser(prog="python -m models.sweep_slicing", description=__doc__.split("\n")[0])
    p.add_argument("--weights", required=True, help="an .onnx detector")
    p.add_argument("--data", required=True, help="dataset folder holding data.yaml")
    p.add_argument("--split", default="val")
    p.add_argument("--settings", nargs="+", default=list(DEFAULT_SETTINGS), metavar="GRIDxTILE[/MAX_SIDE]")
    p.add_argument("--json", dest="json_path", default=None, metavar="PATH")
    a = p.parse_args(argv)
    data = Path(a.data)
    data_yaml = data / "data.yaml" if data.is_dir() else data
    if not data_yaml.is_file():
        raise SystemExit(f"semmap: error: no data.yaml at {data_yaml}")
    try:
        slicings = [parse_setting(s) for s in a.settings]
    except InputError as e:
        raise SystemExit(f"semmap: error: --settings: {e}") from None
    rows = []
    for label, sl in [("off", None), *zip(a.settings, slicings, strict=True)]:
        r = evaluate_by_size(Path(a.weights), data_yaml, a.split, slicing=sl)
        r["setting"] = label
        r["max_side"] = None if sl is None else sl.max_side
        rows.append(r)
        print(f"{label:<12} {_line(r)}  ({r['seconds']:.0f} s)", file=sys.stderr, flush=True)
    print(f"mask AP50 on {rows[0]['images']} images of {data_yaml} ({a.split}), best first")
    for r in sorted(rows, key=lambda r: -(r["mask_ap50"]["all"]["mAP50"] or 0.0)):
        print(f"{r['setting']:<12} {_line(r)}")
    if a.json_path:
        Path(a.json_path).write_text(json.dumps({"weights": a.weights, "data": str(data_yaml), "runs": rows},
                                                indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
