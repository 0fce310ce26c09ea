"""models.train in the training env: results.csv read without polars, a whole (tiny) run with polars hidden.

A GPU machine without package access gets only carried wheels (models/train_gpu.sh), and polars is ultralytics' one
50 MB dependency.
Run where the training extra is installed: ``PYTHONPATH=. .venv-train/bin/python -m pytest tests/models``.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")
pytest.importorskip("ultralytics")

from models.train import read_results_csv

REPO = Path(__file__).resolve().parents[2]


def test_results_csv_reads_as_ultralytics_reads_it_with_polars() -> None:
    pl = pytest.importorskip("polars")
    real = REPO / "models" / "weights" / "training" / "msyolo" / "results-stage4.csv"
    ours = read_results_csv(real)
    assert len(ours["epoch"]) == 19 and ours["metrics/mAP50(M)"][0] == pytest.approx(0.54059, abs=1e-6)
    theirs = pl.read_csv(real.read_bytes(), infer_schema_length=None).to_dict(as_series=False)
    assert ours == theirs and [type(v[0]) for v in ours.values()] == [type(v[0]) for v in theirs.values()]
    assert read_results_csv(REPO / "no-such.csv") == {}


@pytest.mark.slow
def test_a_run_trains_and_checkpoints_with_polars_hidden(tmp_path: Path) -> None:
    import cv2
    import numpy as np

    from engine.classes import CLASSES

    d = tmp_path / "ds"
    rng = np.random.default_rng(0)
    for split in ("train", "val"):
        (d / "images" / split).mkdir(parents=True)
        (d / "labels" / split).mkdir(parents=True)
        for i in range(4):
            img = rng.integers(0, 255, (64, 64, 3), dtype=np.uint8)
            cv2.rectangle(img, (10, 10), (40, 50), (255, 255, 255), -1)
            cv2.imwrite(str(d / "images" / split / f"{i}.jpg"), img)
            (d / "labels" / split / f"{i}.txt").write_text("0 0.15 0.15 0.63 0.15 0.63 0.78 0.15 0.78\n")
    names = "\n".join(f"  {i}: {c}" for i, c in enumerate(CLASSES))
    (d / "data.yaml").write_text(f"train: images/train\nval: images/val\nnames:\n{names}\n")  # no path, as packed
    hide = tmp_path / "hide" / "polars"
    hide.mkdir(parents=True)
    (hide / "__init__.py").write_text("raise ImportError('polars hidden: the GPU box has none')\n")
    env = {**os.environ, "PYTHONPATH": f"{hide.parent}{os.pathsep}{REPO}", "YOLO_OFFLINE": "1", "MPLBACKEND": "Agg"}
    cmd = [sys.executable, "-m", "models.train", "--arch", "msyolo", "--data", str(d), "--imgsz", "64",
           "--epochs", "1", "--batch", "2", "--workers", "0", "--cache", "none", "--no-plots",
           "--project", str(tmp_path / "runs"), "--name", "t"]
    r = subprocess.run(cmd, env=env, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    run = tmp_path / "runs" / "t"
    assert (run / "weights" / "last.pt").stat().st_size > 1e6
    assert len(read_results_csv(run / "results.csv")["epoch"]) == 1
