"""``semmap model ...``: the detector's architecture, training, export, evaluation, benchmark, tuned metadata and
datasets.

``info``, ``train``, ``export`` and ``eval`` need torch and ultralytics (AGPL-3.0, the ``train`` extra), which
live in a separate environment (``.venv-train``: ultralytics needs opencv-python, which clashes with the
runtime's opencv-python-headless). These commands re-run themselves there as ``python -m models.<x>`` with the
arguments exactly as given and the repository on ``PYTHONPATH``; ``SEMMAP_TRAIN_PYTHON`` names another
interpreter. Their arguments are defined once, by ``models.<x>.add_arguments``, which imports no torch, so that
``--help`` and argument errors come from here. The other actions run here, on onnxruntime and numpy only.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

from app.cli.args import REPO, add_json
from app.cli.output import write_json

WEIGHTS = REPO / "models" / "weights"
TRAIN_VENV_PYTHON = REPO / ".venv-train" / "bin" / "python"
TRAIN_SETUP = (
    "python3.11 -m venv .venv-train && .venv-train/bin/pip install torch==2.14.1 torchvision==0.29.1 && "
    ".venv-train/bin/pip install ultralytics==8.4.190 onnx onnxruntime scipy matplotlib"
)
TORCH_COMMANDS = {"info": "info", "train": "train", "export": "export", "eval": "evaluate"}
"""``semmap model ACTION`` -> its module in ``models/``."""


def _models_module(name: str) -> Any:
    """``models.<name>`` from the repository checkout (its argument definitions import no torch)."""
    if not (REPO / "models" / f"{name}.py").is_file():
        raise SystemExit(f"semmap: error: models/{name}.py not found beside the app ({REPO}); run from a checkout")
    if str(REPO) not in sys.path:
        sys.path.insert(0, str(REPO))
    import importlib

    return importlib.import_module(f"models.{name}")


def train_python() -> Path | None:
    """The training environment's interpreter, if there is one."""
    env = os.environ.get("SEMMAP_TRAIN_PYTHON")
    p = Path(env) if env else TRAIN_VENV_PYTHON
    return p if p.is_file() else None


def _run_in_train_env(module: str, argv: list[str]) -> int:
    py = train_python()
    if py is None:
        print(
            f"semmap: error: `semmap model {module}` needs torch + ultralytics in the training "
            f"environment, expected {TRAIN_VENV_PYTHON} (or SEMMAP_TRAIN_PYTHON). "
            f"Create it from the repository root: {TRAIN_SETUP}",
            file=sys.stderr,
        )
        return 2
    env = dict(os.environ)
    import app

    if app.BLAS_THREADS_SET_HERE:
        env.pop("OPENBLAS_NUM_THREADS", None)  # training wants every BLAS thread; that default is the service's
    env["PYTHONPATH"] = os.pathsep.join([str(REPO), *([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])])
    return subprocess.call([str(py), "-m", f"models.{module}", *argv], env=env)


def handed_over(args: argparse.Namespace) -> list[str]:
    """The arguments after ``model ACTION`` exactly as the user gave them (``main`` keeps the command line)."""
    line = list(args.command_line)
    return line[line.index(args.model_command, line.index("model") + 1) + 1 :]


def _no_models_folder(args: argparse.Namespace) -> int:
    print(f"semmap: error: `semmap model {args.model_command}` needs the repository's models/ folder beside app/ "
          f"(looked in {REPO / 'models'}); run it from a source checkout", file=sys.stderr)  # fmt: skip
    return 2


def _torch_command(args: argparse.Namespace) -> int:
    argv = handed_over(args)
    if args.model_command == "eval" and (getattr(args, "by_size_only", False) or getattr(args, "data", None) is None):
        # semmap's own detector only (--by-size-only, --negatives without --data): no torch, runs here
        return int(_models_module("evaluate").main(argv))
    return _run_in_train_env(TORCH_COMMANDS[args.model_command], argv)


# ---------------------------------------------------------------------------------------------------- bench
def default_bench_cases() -> list[tuple[str, Path]]:
    """The shipped ONNX files: MS-YOLO and YOLOv8n-seg, FP32 and INT8, at 320 and 640."""
    cases = []
    for size in (320, 640):
        for arch in ("msyolo", "yolov8n-seg"):
            for suffix in ("", "-int8"):
                p = WEIGHTS / f"{arch}-{size}{suffix}.onnx"
                if p.is_file():
                    cases.append((f"{arch}-{size}-{'int8' if suffix else 'fp32'}", p))
    return cases


def cmd_bench(args: argparse.Namespace) -> int:
    import cv2
    import numpy as np

    from engine.detect.bench import BenchCase, baselines_by_size, bench_models
    from engine.detect.slicing import Slicing
    from engine.errors import InputError

    if args.models:
        pairs = []
        for spec in args.models:
            name, sep, path = spec.partition("=")
            pairs.append((name, Path(path)) if sep else (Path(spec).stem, Path(spec)))
    else:
        pairs = default_bench_cases()
    if not pairs:
        raise InputError(f"no ONNX models to time: none shipped in {WEIGHTS} and none given with --models")
    frame_path = Path(args.frame) if args.frame else WEIGHTS / "sample-val.jpg"
    bgr = cv2.imread(str(frame_path))
    if bgr is None:
        raise InputError(f"--frame: expected a readable image, got {str(frame_path)!r}")
    frame = np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    cases = [BenchCase(n, p) for n, p in pairs]
    for spec in args.slices:
        sl = Slicing.parse(spec)
        if sl is not None:
            cases += [BenchCase(f"{n}+{sl.spec}", p, sl) for n, p in pairs]
    if not 0 <= args.period_ms <= 10_000:
        raise InputError(f"--period-ms: expected 0 (back to back) or a period up to 10000 ms, got {args.period_ms:g}")
    res = bench_models(cases, frame, threads=args.threads, rounds=args.rounds,
                       baselines=baselines_by_size([n for n, _ in pairs]), spin=args.spin,
                       period_ms=args.period_ms)  # fmt: skip
    res["frame"] = {"path": str(frame_path), "width": frame.shape[1], "height": frame.shape[0]}
    pace = f"paced at {args.period_ms:g} ms" if args.period_ms else "back to back"
    print(
        f"onnxruntime {args.threads} thread(s), {'spinning' if args.spin else 'no spinning'}, {pace}, "
        f"{args.rounds} rounds {'interleaved' if res['interleaved'] else 'one model after another'}, "
        f"frame {frame.shape[1]}x"
        f"{frame.shape[0]}; network median / p95, whole detector median, ratio to YOLOv8n-seg FP32 same size"
    )
    vnni = {True: "has", False: "has no", None: "may or may not have"}[res["cpu_vnni"]]
    print(f"this CPU {vnni} VNNI (8-bit dot products): without it INT8 may be no faster than FP32 (model card)")
    print(f"{'model':<28} {'size':>4} {'median ms':>10} {'p95 ms':>8} {'e2e ms':>8} {'ratio':>6} {'dets':>5}")
    for n, r in res["models"].items():
        ratio = f"{r['ratio_to_baseline']:.2f}" if "ratio_to_baseline" in r else "-"
        print(
            f"{n:<28} {r['imgsz']:>4} {r['median_ms']:10.2f} {r['p95_ms']:8.2f} {r['e2e_median_ms']:8.2f} "
            f"{ratio:>6} {r['detections_on_frame']:>5}"
        )
    write_json(args.json, res)
    return 0


# ---------------------------------------------------------------------------------------------------- metadata
def cmd_set_conf(args: argparse.Namespace) -> int:
    """Write the tuned score threshold into the model's metadata (``semmap_conf``), in place."""
    from engine.detect.metadata import parse_conf_spec, rewrite_metadata
    from engine.detect.onnx_detector import OnnxDetector

    path = Path(args.model)
    # A ModelError for a file that is not a semmap detector; an explicit threshold skips the stored one, so
    # a model whose semmap_conf is broken can be repaired here.
    before = OnnxDetector(path, conf=0.25)
    old = before.info.metadata.get("semmap_conf", "none (0.25)")
    after = rewrite_metadata(path, {"semmap_conf": parse_conf_spec(args.conf, before.class_names)}, args.note)
    per = "".join(f", {c} {v:g}" for c, v in after.class_conf.items())
    print(f"{path}: semmap_conf {old} -> threshold {after.conf:g}{per}")
    return 0


def cmd_set_confirm(args: argparse.Namespace) -> int:
    """Write the registrar's tuned per-class confirmation rules into the model's metadata (``semmap_confirm``)."""
    from engine.detect.metadata import parse_confirm_spec, rewrite_metadata
    from engine.detect.onnx_detector import OnnxDetector
    from engine.errors import InputError

    path = Path(args.model)
    # rules=False skips the stored semmap_confirm, so that a model whose rules are broken can be repaired here
    before = OnnxDetector(path, conf=0.25, rules=False)
    old = before.info.metadata.get("semmap_confirm", "none")
    if args.rules.strip().lower() == "none" and args.note:
        raise InputError("--note describes rules; `none` removes them (and their note)")
    rules = parse_confirm_spec(args.rules, list(before.class_names))
    after = rewrite_metadata(path, {"semmap_confirm": json.dumps(rules) if rules else None}, args.note)
    new = ", ".join(f"{c} {n}/{m}" for c, (n, m) in after.class_confirm.items()) or "none (the registrar's defaults)"
    print(f"{path}: semmap_confirm {old} -> {new}")
    return 0


def cmd_apply_sweep(args: argparse.Namespace) -> int:
    """Store each class's best sweep setting (``semmap eval --sweep-* --json``) in ONNX models' metadata."""
    from engine.detect.metadata import rewrite_metadata, tuned_metadata
    from engine.detect.onnx_detector import OnnxDetector
    from engine.errors import InputError
    from engine.eval.tuning import choose_from_sweep
    from engine.registration.config import WEAK_CONF

    try:
        report = json.loads(Path(args.sweep).read_text())
    except (OSError, ValueError) as e:
        raise InputError(f"{args.sweep}: not a readable JSON report: {e}") from None
    choice = choose_from_sweep(report, args.select, source=args.sweep)
    run = choice.run
    note = args.note or (
        f"per class, best {'F1' if args.select == 'peak' else 'F1 averaged with the neighbouring thresholds'} of "
        f"`semmap eval` sweep {Path(args.sweep).name} on buildings "
        f"{','.join(str(s) for s in run.get('seeds', []))} (detector {run.get('detector')})"
    )
    print(f"{args.sweep}: buildings {run.get('seeds')}, detector {run.get('detector')}; per class ({args.select}):")
    for cls, name in choice.best.items():
        f1 = report.get(name, {}).get("per_class", {}).get(cls, {}).get("f1")
        print(f"  {cls:<18} {name:<22} F1 {f1:.3f}" if f1 is not None else f"  {cls:<18} {name}")
    models = []
    for model in args.models:  # every file loads and has the sweep's classes before any is rewritten
        path = Path(model)
        before = OnnxDetector(path)
        unknown = sorted(set(choice.settings) - set(before.class_names))
        if unknown:
            raise InputError(f"{path}: the sweep has classes the model lacks: {', '.join(unknown)}")
        if path.name != Path(str(run.get("detector"))).name:
            print(f"  note: {path} is not the sweep's detector file; its classes' settings are taken as they are")
        models.append((path, before))
    weak = run.get("weak_conf")  # absent in reports from before weak evidence: none
    if weak != WEAK_CONF:
        print(f"  note: the sweep ran with weak evidence from {weak if weak is not None else 'nowhere (none)'}; the "
              f"service and semmap eval use {WEAK_CONF:g} by default (SEMMAP_DETECTOR_WEAK_CONF, --weak-conf), so "
              "these settings were tuned for other conditions")  # fmt: skip
    settings = {c: (s.conf, s.confirm) for c, s in choice.settings.items()}
    for path, before in models:
        after = rewrite_metadata(path, tuned_metadata(before, settings), note=note)
        per = ", ".join(f"{c} {after.class_conf.get(c, after.conf):g} {'/'.join(map(str, after.class_confirm[c]))}"
                        if c in after.class_confirm else f"{c} {after.class_conf.get(c, after.conf):g}"
                        for c in after.class_names)  # fmt: skip
        print(f"{path}: {per}")
    return 0


# ---------------------------------------------------------------------------------------------------- datasets
def cmd_dataset_validate(args: argparse.Namespace) -> int:
    from engine.detect import validate_dataset

    r = validate_dataset(args.dir)
    print(f"{r.root}: images {r.images}, instances {r.instances}")
    for e in r.errors[: args.max_errors]:
        print(f"  {e}")
    if len(r.errors) > args.max_errors:
        print(f"  ... and {len(r.errors) - args.max_errors} more")
    write_json(args.json, r.as_dict())
    if r.ok:
        print("ok")
        return 0
    print(f"semmap: error: {len(r.errors)} problem(s) in the dataset", file=sys.stderr)
    return 2


def cmd_dataset_labelme(args: argparse.Namespace) -> int:
    from engine.detect import convert_labelme_folder

    counts = convert_labelme_folder(args.src, args.out)
    print(f"converted {counts['files']} Labelme files ({counts['instances']} polygons) to {args.out}")
    return 0


def cmd_dataset_pack(args: argparse.Namespace) -> int:
    from app.progress import Progress
    from engine.detect import pack_dataset

    r = pack_dataset(args.src, args.out, args.imgsz, args.quality, progress=Progress("pack", 1))
    print(f"packed {r['images']['train']} train + {r['images']['val']} val images "
          f"({sum(r['instances'].values())} instances) into {r['out']}: {r['bytes'] / 1e6:.1f} MB at "
          f"{r['imgsz']} px, JPEG quality {r['quality']}")  # fmt: skip
    return 0


# ---------------------------------------------------------------------------------------------------- parsers
def register(sub: Any) -> None:
    model = sub.add_parser("model", help="the MS-YOLO detector: info, train, export, eval, bench, autolabel, dataset")
    actions = model.add_subparsers(dest="model_command", required=True, metavar="ACTION")
    helps = {
        "info": "parameters and GFLOPs (640/320) of MS-YOLO and YOLOv8n-seg next to the paper's [training env]",
        "train": "train MS-YOLO or YOLOv8n-seg on a YOLO-seg dataset [training env]",
        "export": "ONNX FP32 + INT8 QDQ with metadata [training env]",
        "eval": "P, R, mAP50, mAP50-95 for boxes and masks per class on the validation split [training env]",
    }
    for action, module in TORCH_COMMANDS.items():
        p = actions.add_parser(action, help=helps[action], description=helps[action])
        if (REPO / "models" / f"{module}.py").is_file():
            _models_module(module).add_arguments(p)
            p.set_defaults(func=_torch_command)
        else:  # an installed package without the checkout's models/: the rest of the CLI must still work
            p.set_defaults(func=_no_models_folder)

    b = actions.add_parser("bench", help="onnxruntime latency medians of the shipped models, with ratios")
    b.add_argument(
        "--models",
        nargs="*",
        default=None,
        metavar="NAME=PATH",
        help="ONNX files to time, as NAME=PATH or PATH (named by its stem; default: every msyolo/yolov8n-seg "
        "file in models/weights). A NAME yolov8n-seg-SIZE or yolov8n-seg-SIZE-fp32 is the ratios' baseline at SIZE",
    )
    b.add_argument("--threads", type=int, default=2, help="onnxruntime intra-op threads")
    b.add_argument("--rounds", type=int, default=50)
    b.add_argument(
        "--spin",
        action="store_true",
        help="let onnxruntime's worker threads busy-wait (faster with --threads 2, burns the cores)",
    )
    b.add_argument(
        "--period-ms",
        type=float,
        default=0.0,
        metavar="MS",
        help="time a paced stream: idle between calls to fill this period (33 = 30 Hz; default 0: back to back)",
    )
    b.add_argument("--frame", default=None, help="RGB image to run the detector on (default: a shipped val frame)")
    b.add_argument(
        "--slices",
        nargs="+",
        default=[],
        metavar="GRIDxTILE",
        help="also time each model run sliced (e.g. 2x0.6: the frame whole and in 2x2 tiles, 5 passes; "
        "named NAME+2x0.6; its whole-detector time holds every pass)",
    )
    add_json(b, "the timings")
    b.set_defaults(func=cmd_bench)

    sc = actions.add_parser(
        "set-conf",
        help="store a tuned score threshold in an ONNX model's metadata (the detector's default from then on)",
        description="Store a score threshold (chosen with `semmap eval --sweep-conf` on buildings you do not "
        "report on) as the model's semmap_conf metadata; the service and semmap eval use it unless "
        "SEMMAP_DETECTOR_CONF / --conf override it.",
    )
    sc.add_argument("model", help="ONNX model file (rewritten in place)")
    sc.add_argument("conf", help="a score in [0, 1] for every class, or CLASS=SCORE,...[,default=SCORE]")
    sc.add_argument("--note", default=None, help="how it was chosen (kept in the metadata as semmap_conf_note)")
    sc.set_defaults(func=cmd_set_conf)

    sr = actions.add_parser(
        "set-confirm",
        help="store the registrar's tuned per-class confirmation rules (N of the last M frames) in an ONNX model",
        description="Store confirmation rules chosen with `semmap eval --sweep-confirm` on buildings you do not "
        "report on as the model's semmap_confirm metadata: the service and semmap eval then map this "
        "detector's detections with them (SEMMAP_REGISTRAR_CONFIRM / --confirm override them for every "
        "class). Classes not named keep the registrar's defaults (3/5).",
    )
    sr.add_argument("model", help="ONNX model file (rewritten in place)")
    sr.add_argument("rules", help="CLASS=N/M,... (e.g. door=5/8,fire_hydrant=5/8), or none to remove them")
    sr.add_argument("--note", default=None, help="how they were chosen (kept as semmap_confirm_note)")
    sr.set_defaults(func=cmd_set_confirm)

    ap = actions.add_parser(
        "apply-sweep",
        help="store each class's best threshold and rule from a `semmap eval` sweep in ONNX models",
        description="Read the JSON report of `semmap eval --sweep-conf ... --sweep-confirm ... --json FILE` (run "
        "on buildings you do not report on, with the detector these models share) and store, per class, "
        "the setting with the best F1 there (ties: higher precision, then the higher threshold) as the "
        "models' semmap_conf and semmap_confirm metadata; what a variant did not change is stored as the sweep "
        "ran it (its --conf/--confirm, else the sweep detector's own values). The same as set-conf and "
        "set-confirm with those values, for several files at once; a file whose load fails is not rewritten.",
    )
    ap.add_argument("sweep", help="the sweep's JSON report")
    ap.add_argument("models", nargs="+", help="ONNX model files (rewritten in place), e.g. all four sizes/precisions")
    ap.add_argument("--note", default=None, help="how it was chosen (default: the sweep's buildings and detector)")
    ap.add_argument(
        "--select", choices=("peak", "smooth"), default="peak",
        help="peak (default): each class's highest F1; smooth: the highest F1 averaged with the next lower and "
        "higher threshold of the same rule, so a threshold inside a plateau of high F1 wins over one at its edge "
        "(then ties as peak)",
    )  # fmt: skip
    ap.set_defaults(func=cmd_apply_sweep)

    from app.autolabel import register as register_autolabel

    register_autolabel(actions)

    d = actions.add_parser("dataset", help="check a YOLO-seg dataset; convert Labelme annotations; pack a copy")
    dsub = d.add_subparsers(dest="dataset_command", required=True, metavar="ACTION")
    v = dsub.add_parser("validate", help="bad polygons, class ids out of range, labels without images, class names")
    v.add_argument("dir", help="dataset folder holding data.yaml")
    add_json(v, "the report")
    v.add_argument("--max-errors", type=int, default=50)
    v.set_defaults(func=cmd_dataset_validate)
    lm = dsub.add_parser("from-labelme", help="Labelme JSON polygons -> YOLO-seg label files")
    lm.add_argument("src", help="folder of Labelme .json files")
    lm.add_argument("--out", required=True, help="labels folder to write (one .txt per image)")
    lm.set_defaults(func=cmd_dataset_labelme)
    pk = dsub.add_parser(
        "pack",
        help="a shrunk copy (images at the training size) to carry to another machine",
        description="Copy a valid dataset with its images shrunk to --imgsz on the long side (the "
        "size the trainer letterboxes them to anyway) and re-encoded as JPEG; labels unchanged; "
        "the new data.yaml resolves its splits beside itself. See models/train_gpu.sh.",
    )
    pk.add_argument("src", help="dataset folder holding data.yaml")
    pk.add_argument("--out", required=True, help="new folder to write")
    pk.add_argument(
        "--imgsz",
        type=int,
        default=320,
        help="long side in pixels (default 320; at least the size you will train at); never enlarged",
    )
    pk.add_argument("--quality", type=int, default=85, help="JPEG quality 1-100 (default 85)")
    pk.set_defaults(func=cmd_dataset_pack)
