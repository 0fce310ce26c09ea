"""The command line as a user runs it: real subprocesses, real fixture files."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from engine import OccupancyMap


def semmap(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "app.cli", *args], capture_output=True, text=True, check=check, timeout=300
    )


def test_help_lists_the_commands() -> None:
    out = semmap("--help").stdout
    for word in ("bench", "import", "rgbd", "map"):
        assert word in out


def test_import_paper_registers_six_landmarks_and_writes_files(fixtures: Path, tmp_path: Path) -> None:
    out = semmap("import", "paper", str(fixtures / "paper-map1"), "--out", str(tmp_path))
    assert "-> 6 landmarks (paper: 6)" in out.stdout
    result = json.loads((tmp_path / "landmarks.json").read_text())
    assert len(result["landmarks"]) == 6 and len(result["comparison"]) == 6
    saved = OccupancyMap.load(tmp_path / "map.yaml")
    original = OccupancyMap.load(fixtures / "paper-map1" / "map.yaml")
    assert (saved.data == original.data).all()
    state = json.loads((tmp_path / "registrar_state.json").read_text())
    assert state["version"] == 1 and len(state["landmarks"]) == 6


def test_rgbd_builds_a_map_from_real_frames(fixtures: Path, tmp_path: Path) -> None:
    out = semmap("rgbd", str(fixtures / "redwood-rgbd"), "--out", str(tmp_path))
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["frames"] == 5 and all(p["median_nn_m"] < 0.01 for p in report["pairs"])
    info = json.loads(semmap("map", "info", str(tmp_path / "map.yaml"), "--json").stdout)
    assert info["cells"]["occupied"] > 100 and info["cells"]["free"] > 200
    assert "occupancy grid" in out.stdout


@pytest.mark.slow
def test_bench_engine_writes_the_documented_json(tmp_path: Path) -> None:
    path = tmp_path / "bench.json"
    semmap("bench", "engine", "--frames", "4", "--rounds", "2", "--quiet", "--json", str(path))
    result = json.loads(path.read_text())
    for key in ("frames_per_s", "median_ms", "p95_ms", "baseline_median_ms", "ratio_to_baseline",
                "register_with_doorways_median_ms", "register_with_doorways_p95_ms"):  # fmt: skip
        assert result[key] > 0
    assert result["instances_per_frame_median"] == 10 and result["frames_timed"] == 8


def test_bad_input_gets_a_clear_error_and_exit_code(tmp_path: Path) -> None:
    bad = semmap("map", "info", str(tmp_path / "missing.yaml"), check=False)
    assert bad.returncode == 2 and "cannot read map YAML" in bad.stderr and "Traceback" not in bad.stderr
    (tmp_path / "m.yaml").write_text("image: m.pgm\n")
    bad = semmap("map", "info", str(tmp_path / "m.yaml"), check=False)
    assert bad.returncode == 2 and "missing required fields" in bad.stderr
    bad = semmap("import", "paper", str(tmp_path), check=False)
    assert bad.returncode == 2 and "semmap: error" in bad.stderr


@pytest.mark.slow
def test_sim_record_then_replay_scores_without_rendering(tmp_path: Path) -> None:
    seq = tmp_path / "seq"
    semmap("sim", "record", "--seed", "2", "--out", str(seq), "--frames", "40", "--resolution", "320x240")
    meta = json.loads((seq / "meta.json").read_text())
    assert meta["frames"] == 40 and meta["camera_info"]["width"] == 320
    out = semmap("sim", "replay", str(seq), "--method", "semmap,naive", "--json", str(tmp_path / "r.json"))
    assert "40 frames replayed" in out.stdout
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["naive"]["overall"]["landmarks"] >= report["semmap"]["overall"]["landmarks"]
    again = semmap("sim", "record", "--seed", "2", "--out", str(seq), "--frames", "5", check=False)
    assert again.returncode == 2 and "already holds" in again.stderr


@pytest.mark.slow
def test_sim_dataset_writes_yolo_seg_split_by_building(tmp_path: Path) -> None:
    out = tmp_path / "ds"
    semmap("sim", "dataset", "--out", str(out), "--images", "10", "--images-per-building", "4")
    data = (out / "data.yaml").read_text()
    assert "train: images/train" in data and "5: evacuation_box" in data
    manifest = json.loads((out / "manifest.json").read_text())
    train, val = manifest["splits"]["train"], manifest["splits"]["val"]
    assert train["images"] + val["images"] == 10
    assert not set(train["building_seeds"]) & set(val["building_seeds"])
    labels = list((out / "labels" / "train").glob("*.txt"))
    assert len(labels) == train["images"] == len(list((out / "images" / "train").glob("*.jpg")))
    rows = [ln.split() for p in labels for ln in p.read_text().splitlines()]
    assert rows and all(int(r[0]) in range(6) and len(r) >= 7 and len(r) % 2 == 1 for r in rows)
    assert all(0.0 <= float(v) <= 1.0 for r in rows for v in r[1:])


def test_eval_refuses_bad_arguments() -> None:
    bad = semmap("eval", "--method", "semmap,magic", check=False)
    assert bad.returncode == 2 and "unknown methods" in bad.stderr
    bad = semmap("eval", "--seeds", "1,x", check=False)
    assert bad.returncode == 2 and "comma-separated integers" in bad.stderr
    bad = semmap("eval", "--resolution", "300x300", check=False)
    assert bad.returncode == 2 and "4:3" in bad.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--sweep-conf", "0.3,1.5"], "scores in [0, 1]"),
        (["--sweep-gate", "0.3,-1"], "positive numbers"),
        (["--confirm", "6/5"], "1 <= N <= M"),
        (["--sweep-confirm", "3/5,x"], "N/M"),
    ],
)
def test_eval_tuning_options_refuse_bad_values(
    args: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    from app.cli import main

    with pytest.raises(SystemExit) as e:
        main(["eval", "--frames", "1", *args])
    assert e.value.code == 2 and message in capsys.readouterr().err


def test_eval_errors_lists_causes_in_the_output_and_the_json(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from app.cli import main

    out = tmp_path / "eval.json"
    args = ["eval", "--seeds", "6", "--frames", "600", "--workers", "1", "--method", "semmap", "--quiet"]
    assert main([*args, "--errors", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    report = json.loads(out.read_text())
    causes, listed = report["_errors"]["causes"], report["_errors"]["buildings"]
    missed = sum(n for per in causes["missed_objects"].values() for n in per.values())
    assert missed == report["semmap"]["overall"]["gt_objects"] - report["semmap"]["overall"]["true_positives"] > 0
    assert [b["seed"] for b in listed] == [6] and len(listed[0]["missed_objects"]) == missed
    assert f"missed objects: {missed}" in text and "semmap's errors by likeliest cause" in text
    assert main(["eval", "--frames", "1", "--method", "paper", "--errors"]) == 2
    assert "listing errors needs the semmap method" in capsys.readouterr().err


def test_best_per_class_reproduces_the_shipped_settings_from_their_sweep() -> None:
    """Ties (equal F1 and precision) go to the higher threshold: session 6's stored values, from its report."""
    from app.cli import best_per_class
    from engine.eval import Variant

    path = Path(__file__).parents[2] / "models" / "weights" / "training" / "msyolo" / "sweep-seeds6-10-stage5.json"
    report = json.loads(path.read_text())
    confs = [0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6, 0.65]
    variants = [Variant(conf=c, confirm=r) for c in confs for r in [(3, 5), (5, 8)]]
    assert {c: n for c, (n, _f1) in best_per_class(report, variants).items()} == {
        "door": "semmap@c0.55/3of5", "rubbish_bin": "semmap@c0.35/3of5", "bench": "semmap@c0.65/3of5",
        "fire_extinguisher": "semmap@c0.55/3of5", "fire_hydrant": "semmap@c0.65/3of5",
        "evacuation_box": "semmap@c0.6/3of5",
    }  # fmt: skip


def _sweep_report(lines: dict[tuple[int, int], dict[float, float]]) -> dict:  # type: ignore[type-arg]
    """A sweep report whose door scores F1 ``lines[rule][conf]`` (precision 1) and whose other classes are absent."""
    report: dict = {"_run": {"detector": "m.onnx", "conf": 0.25, "seeds": [6]}}  # type: ignore[type-arg]
    for (n, m), f1s in lines.items():
        for c, f1 in f1s.items():
            report[f"semmap@c{c:g}/{n}of{m}"] = {"per_class": {"door": {"f1": f1, "precision": 1.0, "gt_objects": 9}}}
    return report


def test_smooth_selection_prefers_the_inside_of_a_plateau_to_its_edge() -> None:
    from app.cli import best_per_class
    from engine.eval import Variant

    line = {0.5: 0.95, 0.6: 0.95, 0.7: 0.95, 0.8: 1.0, 0.9: 0.6}
    report = _sweep_report({(3, 5): line})
    variants = [Variant(conf=c, confirm=(3, 5)) for c in line]
    assert best_per_class(report, variants) == {"door": ("semmap@c0.8/3of5", 1.0)}  # the peak, next to a cliff
    # smooth: 0.7 scores (0.95 + 0.95 + 1.0) / 3, 0.8 only (0.95 + 1.0 + 0.6) / 3
    assert best_per_class(report, variants, "smooth") == {"door": ("semmap@c0.7/3of5", 0.95)}
    # neighbours are taken along one rule's thresholds, never across rules
    other = {0.5: 0.0, 0.6: 0.0, 0.7: 0.0, 0.8: 0.97, 0.9: 0.0}
    both = _sweep_report({(3, 5): line, (5, 8): other})
    variants += [Variant(conf=c, confirm=(5, 8)) for c in other]
    assert best_per_class(both, variants, "smooth") == {"door": ("semmap@c0.7/3of5", 0.95)}
    with pytest.raises(ValueError, match="select"):
        best_per_class(report, variants, "median")


def test_keys_list_says_when_there_are_none(tmp_path: Path) -> None:
    db = f"sqlite:///{tmp_path / 'keys.db'}"
    out = semmap("keys", "list", "--database", db).stdout
    assert "no API keys in" in out and "keys.db" in out and "semmap keys create" in out
    semmap("keys", "create", "--role", "admin", "--name", "ops", "--database", db)
    listed = semmap("keys", "list", "--database", db).stdout
    assert "no API keys" not in listed and "ops" in listed and "active" in listed


def test_the_default_database_is_the_same_from_any_folder(tmp_path: Path) -> None:
    import os

    env = {k: v for k, v in os.environ.items() if k != "SEMMAP_DATABASE_URL"}
    env["XDG_DATA_HOME"] = str(tmp_path / "xdg")
    root = Path(__file__).resolve().parents[2]
    env["PYTHONPATH"] = str(root)

    def run(cwd: Path, *args: str) -> subprocess.CompletedProcess[str]:
        cwd.mkdir(exist_ok=True)
        return subprocess.run(
            [sys.executable, "-m", "app.cli", *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=300
        )

    assert run(tmp_path / "a", "keys", "create", "--role", "admin", "--name", "ops").returncode == 0
    listed = run(tmp_path / "b", "keys", "list")
    assert "ops" in listed.stdout, listed
    assert (tmp_path / "xdg" / "semmap" / "semmap.db").exists()
    assert not (tmp_path / "a" / "data").exists() and not (tmp_path / "b" / "data").exists()
    missing = run(tmp_path / "b", "query", "--map", "lobby", "nearest door")
    assert missing.returncode == 2 and str(tmp_path / "xdg" / "semmap" / "semmap.db") in missing.stderr
