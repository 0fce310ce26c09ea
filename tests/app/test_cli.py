"""The command line as a user runs it: real subprocesses, real fixture files."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from engine import OccupancyMap


def semmap(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "app.cli", *args], capture_output=True, text=True, check=check, timeout=300
    )


COMMANDS = ["bench", "import", "rgbd", "eval", "sim", "map", "model", "serve", "demo", "robot", "query", "keys",
            "replay", "ros2", "export"]  # fmt: skip


def test_help_lists_the_commands() -> None:
    out = semmap("--help").stdout
    listed = re.findall(r"^    (\S+)(?:\s|$)", out.split("positional arguments:")[1].split("options:")[0], re.MULTILINE)
    assert listed == COMMANDS


@pytest.mark.parametrize("command", [[c] for c in COMMANDS] + [["model", "train"], ["map", "import"]])
def test_every_command_has_help(command: list[str]) -> None:
    out = semmap(*command, "--help")
    assert out.stdout.startswith(f"usage: semmap {' '.join(command)}") and not out.stderr


def test_building_the_parser_imports_no_heavy_library() -> None:
    """``semmap --help`` stays fast: the command modules import what they need when their command runs."""
    code = "import sys, app.cli; app.cli.build_parser(); print(' '.join(sys.modules))"
    names = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    loaded = {n.split(".")[0] for n in names} | {n for n in names if n.startswith("engine.")}
    heavy = {"scipy", "torch", "onnxruntime", "viser", "embreex", "engine.sim", "fastapi", "sqlalchemy", "uvicorn"}
    assert not loaded & heavy, loaded & heavy


def test_command_modules_share_only_the_leaf_modules() -> None:
    """No import circle: a command module imports, of the CLI, only ``args``, ``output`` and ``database``, which
    import no other part of it; the package imports the command modules."""
    import ast

    folder = Path(__file__).resolve().parents[2] / "app" / "cli"
    leaves = {"args", "output", "database"}
    for path in folder.glob("*.py"):
        if path.stem == "__init__":
            continue
        tree = ast.parse(path.read_text())
        used = {a.name.split(".")[2] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names
                if a.name.startswith("app.cli.")}  # fmt: skip
        for n in ast.walk(tree):
            if isinstance(n, ast.ImportFrom) and n.module == "app.cli":
                used |= {a.name for a in n.names}
            elif isinstance(n, ast.ImportFrom) and (n.module or "").startswith("app.cli."):
                used.add((n.module or "").split(".")[2])
        if path.stem in leaves or path.stem == "__main__":
            assert used <= ({"main"} if path.stem == "__main__" else set()), (path.name, used)
        else:
            assert used <= leaves, (path.name, used)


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
    info = json.loads(semmap("map", "info", str(tmp_path / "map.yaml"), "--json", "-").stdout)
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
