"""`models/combine.sh`: several `semmap sim dataset` folders in one, as the recipe builds the wide sets."""

from __future__ import annotations

import subprocess
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "models" / "combine.sh"


def _dataset(root: Path, seed: int, train: int, val: int) -> Path:
    """A folder shaped like `semmap sim dataset` output: data.yaml, images/ and labels/ per split."""
    for split, n in (("train", train), ("val", val)):
        for kind in ("images", "labels"):
            (root / kind / split).mkdir(parents=True)
        for i in range(n):
            name = f"b{seed}_{i:06d}"
            (root / "images" / split / f"{name}.jpg").write_bytes(b"\xff\xd8" + name.encode())
            (root / "labels" / split / f"{name}.txt").write_text(f"0 0.1 0.1 0.2 0.1 0.2 0.2 # {name}\n")
    (root / "data.yaml").write_text(f"path: {root}\ntrain: images/train\nval: images/val\nnames:\n  0: door\n")
    return root


def _run(*args: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["bash", str(SCRIPT), *map(str, args)], capture_output=True, text=True, timeout=60)


def test_combine_links_every_training_split_and_the_base_validation_split(tmp_path: Path) -> None:
    base = _dataset(tmp_path / "base", 1000, train=3, val=2)
    extra = _dataset(tmp_path / "extra", 2000, train=4, val=1)
    out = tmp_path / "wide"
    r = _run(out, base, extra)
    assert r.returncode == 0, r.stderr
    assert "7 training and 2 validation images" in r.stdout
    train = sorted(p.name for p in (out / "images" / "train").iterdir())
    assert len(train) == 7 and train[0] == "b1000_000000.jpg" and train[-1] == "b2000_000003.jpg"
    val = sorted(p.name for p in (out / "labels" / "val").iterdir())
    assert val == ["b1000_000000.txt", "b1000_000001.txt"]  # the extra set's validation building is left out
    link = out / "labels" / "train" / "b2000_000002.txt"
    assert link.is_symlink() and link.read_text().endswith("# b2000_000002\n")
    yaml = (out / "data.yaml").read_text().splitlines()
    assert yaml[0] == f"path: {out.resolve()}" and yaml[1:] == (base / "data.yaml").read_text().splitlines()[1:]


def test_combine_refuses_overlapping_seeds_an_existing_output_and_a_non_dataset(tmp_path: Path) -> None:
    base = _dataset(tmp_path / "base", 1000, train=2, val=1)
    again = _dataset(tmp_path / "again", 1000, train=2, val=1)
    r = _run(tmp_path / "wide", base, again)
    assert r.returncode == 1 and "b1000_000000.jpg is in two datasets" in r.stderr
    assert not (tmp_path / "wide").exists()  # no half-linked set left to train on
    assert _run(tmp_path / "wide", base).returncode == 0
    r = _run(tmp_path / "wide", base)
    assert r.returncode == 2 and "exists" in r.stderr
    r = _run(tmp_path / "other", base, tmp_path)
    assert r.returncode == 2 and "is not a semmap sim dataset" in r.stderr
    assert not (tmp_path / "other").exists()
