"""`semmap model autolabel` as an operator runs it: a map the robot made, its landmarks verified over REST, the
robot's recording labelled from the map (through the service and straight from the database)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from app.client import rest
from engine.detect.dataset import validate_dataset
from tests.app.helpers import cli, messages, stream

pytestmark = pytest.mark.slow


def _mask(line: str, W: int, H: int) -> np.ndarray:
    poly = (np.array(line.split()[1:], float).reshape(-1, 2) * [W, H]).round().astype(np.int32)
    out = np.zeros((H, W), np.uint8)
    cv2.fillPoly(out, [poly], 1)
    return out.astype(bool)


def test_autolabel_from_a_verified_map(server_factory: Any, sequence_dir: Path, tmp_path: Path) -> None:
    db_url = f"sqlite:///{tmp_path / 'semmap.db'}"  # the database path is the same code on PostgreSQL
    server = server_factory(db_url).start()
    src, hello, frames = messages(sequence_dir)
    stream(server.ws, src, hello, frames)
    name = src.map_name
    lms = rest(server.http, "GET", f"/api/v1/maps/{name}/landmarks")
    assert len(lms) >= 3

    out = tmp_path / "unverified"
    r = cli(db_url, "model", "autolabel", "--map", name, "--recording", str(sequence_dir), "--out", str(out),
            "--url", server.http)  # fmt: skip
    assert r.returncode == 2 and "none is verified" in r.stderr, r.stderr

    for lm in lms:  # the operator checks each one in the dashboard (here: the simulator's truth stands in)
        rest(server.http, "PATCH", f"/api/v1/landmarks/{lm['id']}", body={"verified": True})
    out = tmp_path / "labels"
    args = ("--recording", str(sequence_dir), "--every", "2", "--min-pixels", "40", "--json", str(tmp_path / "s.json"))
    r = cli(db_url, "model", "autolabel", "--map", name, "--out", str(out), "--url", server.http, *args)
    assert r.returncode == 0, r.stderr
    assert "train +" in r.stdout and (out / "contact_sheet.jpg").is_file()
    report = validate_dataset(out)
    assert report.ok and sum(report.instances.values()) >= 20, report
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["images"] == {"train": 64, "val": 16}  # 160 frames, every 2nd, the last fifth for val

    # The labels lie on the objects: each label's mask against the simulator's instance of the same class.
    manifest = json.loads((out / "manifest.json").read_text())
    classes = {o.id: o.kind for o in src.world.objects if o.detectable}
    on_object = []
    for item in manifest["frames"]:
        if not item["instances"]:
            continue
        index = int(Path(item["image"]).stem[1:])
        ids = np.load(sequence_dir / "frames" / f"{index:06d}.npz")["instance_ids"].astype(np.int32)
        H, W = ids.shape
        label_file = out / item["image"].replace("images/", "labels/").replace(".jpg", ".txt")
        for line, inst in zip(label_file.read_text().splitlines(), item["instances"], strict=True):
            mask = _mask(line, W, H)
            hit, n = np.unique(ids[mask], return_counts=True)
            best = int(hit[np.argmax(n)])
            on_object.append(classes.get(best) == inst["class"] and n.max() >= 0.5 * mask.sum())
    assert len(on_object) >= 20 and np.mean(on_object) >= 0.9, np.mean(on_object)

    # The same from the database, without a server in between.
    server.stop()
    again = tmp_path / "from-db"
    r = cli(db_url, "model", "autolabel", "--map", name, "--out", str(again), *args)
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "s.json").read_text())["instances"] == summary["instances"]
    r = cli(db_url, "model", "autolabel", "--map", name, "--out", str(again), *args)
    assert r.returncode == 2 and "already holds a dataset" in r.stderr
    r = cli(db_url, "model", "autolabel", "--map", "nowhere", "--out", str(tmp_path / "x"), *args)
    assert r.returncode == 2 and "no map 'nowhere'" in r.stderr
