"""``semmap eval``: score semmap and the baselines against ground truth in simulated buildings, with tuning
sweeps (``--sweep-*``) and error causes (``--errors``). The harness is ``engine.eval``; this module parses,
prints the tables and writes the report."""

from __future__ import annotations

import argparse
from typing import Any

from app.cli import args as types
from app.cli.args import DEFAULT_FIXTURES, add_json
from app.cli.output import write_json


def conf_text(run: dict[str, Any]) -> str:
    """A run's thresholds and rules in one line: ``0.25, door 0.40; semmap's tuned rules door 5/8``."""
    per = run.get("class_conf") or {}
    rules = run.get("class_confirm") or {}
    weak = run.get("weak_conf")
    return (f"{run['conf']:.2f}" + "".join(f", {c} {v:.2f}" for c, v in per.items())
            + ("; semmap's tuned rules " + ", ".join(f"{c} {r}" for c, r in rules.items()) if rules else "")
            + (f"; weak evidence from {weak:g}" if weak is not None and weak < 1 and run["detector"] != "oracle"
               else ""))  # fmt: skip


def format_causes(causes: dict[str, dict[str, dict[str, int]]]) -> str:
    """``--errors``' counts: per class, semmap's wrong landmarks and missed objects by cause."""
    from engine.classes import CLASSES

    titles = {"wrong_landmarks": "wrong landmarks", "missed_objects": "missed objects"}
    lines = ["semmap's errors by likeliest cause (wrong landmark: unmatched; missed: unmatched object):"]
    for kind, title in titles.items():
        per = causes.get(kind, {})
        total = sum(sum(c.values()) for c in per.values())
        lines.append(f"  {title}: {total}")
        for cls in CLASSES:
            if per.get(cls):
                parts = sorted(per[cls].items(), key=lambda kv: (-kv[1], kv[0]))
                lines.append(f"    {cls:<18} " + ", ".join(f"{cause} {n}" for cause, n in parts))
    return "\n".join(lines)


def _print_sweep(report: dict[str, Any], variants: Any) -> None:
    from engine.eval.tuning import best_per_class

    print("sweep (semmap, all classes), best F1 first:")
    print(f"{'variant':<22}{'P':>7}{'R':>7}{'F1':>7}{'lm':>5}{'gt':>5}")
    for name in sorted((v.name for v in variants), key=lambda n: -report[n]["overall"]["f1"]):
        o = report[name]["overall"]
        print(f"{name:<22}{o['precision']:>7.3f}{o['recall']:>7.3f}{o['f1']:>7.3f}"
              f"{o['landmarks']:>5}{o['gt_objects']:>5}")  # fmt: skip
    best = best_per_class(report, variants)
    if best:
        print("best variant per class (F1, then precision, then the higher threshold; the registrar maps each "
              "class on its own):")  # fmt: skip
        for cls, (name, f1) in best.items():
            print(f"  {cls:<18} {name:<22} F1 {f1:.3f}")
        report["_sweep_best_per_class"] = {c: n for c, (n, _f) in best.items()}


def cmd_eval(args: argparse.Namespace) -> int:
    from app.progress import Progress
    from engine.detect.slicing import Slicing
    from engine.eval import EvalConfig, evaluate, format_table
    from engine.eval.tuning import sweep_variants
    from engine.io import compare_with_paper, load_paper_markers, load_paper_rectangles, register_markers
    from engine.registration.config import WEAK_CONF

    methods = tuple(m.strip() for m in args.method.split(",") if m.strip())
    noises = [n.strip() for n in args.noise.split(",") if n.strip()]
    w, h = args.resolution
    full: dict[str, Any] = {}
    sweep = []
    variants = sweep_variants(
        conf=args.sweep_conf, confirm=args.sweep_confirm, gate_m=args.sweep_gate, door_min_m=args.sweep_door_min,
        bench_min_m=args.sweep_bench_min, doorways=args.sweep_doorways, miss_view_cos=args.sweep_miss_view_cos,
        weak_conf=args.sweep_weak_conf, policies=args.sweep_policy,
    )  # fmt: skip
    # One run per noise preset x robot count x frame step; a run is named by what differs from the defaults.
    runs = [(n, k, e) for n in noises for k in args.robots for e in args.every]
    for noise, robots, every in runs:
        cfg = EvalConfig(
            seeds=args.seeds, methods=methods, noise=noise, detector=args.detector, width=w, height=h,
            max_frames=args.frames, workers=args.workers, conf=args.conf, confirm=args.confirm, variants=variants,
            errors=args.errors, doorways=not args.no_doorways, cache=args.cache,
            weak_conf=WEAK_CONF if args.weak_conf is None else args.weak_conf,
            exclusive_masks=not args.overlapping_masks, slicing=Slicing.parse(args.slices),
            robots=robots, every=every,
        )  # fmt: skip
        noise_key = noise
        if len(args.robots) > 1 or robots != 1:
            noise_key += f"/robots={robots}"
        if len(args.every) > 1 or every != 1:
            noise_key += f"/every={every}"
        progress = Progress(f"eval [{noise_key}] buildings", len(cfg.seeds), enabled=not args.quiet)
        progress(0)
        report = evaluate(cfg, progress)
        run = report["_run"]
        print(
            f"\nnoise {noise!r}, detector {cfg.detector}"
            f"{f' sliced {cfg.slicing.spec}' if cfg.slicing else ''} (conf {conf_text(run)}), "
            f"seeds {list(cfg.seeds)}, {w}x{h}"
            f"{f', {robots} robots at once' if robots > 1 else ''}"
            f"{f', 1 frame in {every} ({10 / every:g} Hz)' if every > 1 else ''}: "
            f"{run['frames']} frames, "
            f"wall {run['wall_s']:.0f} s on {cfg.workers} worker(s); render+detect {run['render_and_detect_s']:.0f} s, "
            f"mapping (all methods) {run['map_s']:.0f} s "
            f"({run['frames'] / max(run['render_and_detect_s'], 1e-9):.0f} frames/s rendered); "
            f"peak RSS {run['peak_rss_mb']:.0f} MB"
        )
        print(format_table(report, cfg.method_names()))
        if variants:
            _print_sweep(report, variants)
        if "_errors" in report:
            print(format_causes(report["_errors"]["causes"]))
        full[noise_key] = report
        sweep.append((noise_key, {m: report[m]["overall"]["f1"] for m in methods}))
    if len(sweep) > 1:
        width = max(10, *(len(k) + 2 for k, _ in sweep))
        print("F1 by run:")
        print(f"{'run':<{width}}" + "".join(f"{m:>10}" for m in methods))
        for key, f1s in sweep:
            print(f"{key:<{width}}" + "".join(f"{f1s[m]:>10.3f}" for m in methods))
    paper_dir = DEFAULT_FIXTURES / "paper-map1"
    if (paper_dir / "semantic_markers.yaml").exists():
        reg, stats = register_markers(load_paper_markers(paper_dir / "semantic_markers.yaml"))
        rows = compare_with_paper(reg.landmarks(), load_paper_rectangles(paper_dir / "semantic_rectangles.yaml"))
        print(
            f"\nthe paper's real map: its 610 raw points -> {stats['landmarks']} semmap landmarks "
            f"(paper: {len(rows)}); centre distances "
            + ", ".join(f"{r['paper_label']} {r.get('centre_distance_m', '-')}" for r in rows)
        )
        full["paper_map"] = {"stats": stats, "comparison": rows}
    # One preset: its report at the top level (plus the paper map); a sweep: one key per preset.
    if len(runs) == 1:
        payload = {**full[sweep[0][0]], **({"paper_map": full["paper_map"]} if "paper_map" in full else {})}
    else:
        payload = full
    write_json(args.json, payload)
    return 0


def register(sub: Any) -> None:
    ev = sub.add_parser(
        "eval",
        help="score semmap and baselines against ground truth in simulated buildings",
        description="Drive the simulated robot through one generated building per seed, detect, map with every "
        "method, and score against ground truth (one-to-one matching, same class, centroid within 0.5 m).",
    )
    ev.add_argument("--seeds", type=types.seeds, default=(1, 2, 3, 4, 5), help="building seeds (default 1,2,3,4,5)")
    ev.add_argument(
        "--detector",
        default="oracle",
        help="oracle (ground-truth masks + detector noise), model (the shipped MS-YOLO: INT8, or FP32 on a CPU "
        "without VNNI) or PATH.onnx",
    )
    ev.add_argument("--method", default="semmap,paper,naive,distance", help="comma list of semmap,paper,naive,distance")
    ev.add_argument("--noise", default="default", help="preset(s): none, default, harsh (comma list = sweep)")
    ev.add_argument("--resolution", type=types.resolution, default=(320, 240), metavar="WxH",
                    help="render size (default 320x240)")
    ev.add_argument("--frames", type=int, default=None, help="at most this many frames per building")
    ev.add_argument("--robots", type=types.robot_counts, default=(1,), metavar="K[,K...]",
                    help="K robots map each building at once: the patrol is cut into K stretches driven together, "
                    "their frames interleaved by stamp into one map (default 1; a list runs each, e.g. 1,2,4)")
    ev.add_argument("--every", type=types.frame_steps, default=(1,), metavar="K[,K...]",
                    help="keep every K-th frame: the 10 Hz camera at 10/K Hz (default 1; a list runs each, "
                    "e.g. 1,2,5 for 10, 5 and 2 Hz)")
    ev.add_argument("--workers", type=int, default=2, help="buildings mapped in parallel (default 2)")
    ev.add_argument("--conf", type=float, default=None,
                    help="detector confidence threshold for every class (default: the model's tuned "
                         "semmap_conf, else 0.25; the oracle's detections are all kept)")
    ev.add_argument("--confirm", type=types.confirm, default=None, metavar="N/M",
                    help="semmap's confirmation rule for every class: matched in N of the last M frames "
                         "(default: the model's tuned semmap_confirm rules, else the per-class defaults, 3/5)")
    ev.add_argument("--sweep-conf", type=types.score_list, default=None, metavar="C1,C2,...",
                    help="also run semmap at each of these thresholds on the same frames (a tuning sweep)")
    ev.add_argument("--sweep-confirm", type=types.confirm_list, default=None, metavar="N/M,...",
                    help="also run semmap with each of these confirmation rules (crossed with --sweep-conf)")
    ev.add_argument("--sweep-gate", type=types.positive_list, default=None, metavar="M1,M2,...",
                    help="also run semmap with each of these association gates in metres (crossed with the others)")
    ev.add_argument("--sweep-door-min", type=types.nonneg_list, default=None, metavar="M1,M2,...",
                    help="also run semmap with doors confirmed only once their points span at least this many "
                         "metres (0: no condition; crossed with the others)")
    ev.add_argument("--sweep-bench-min", type=types.nonneg_list, default=None, metavar="M1,M2,...",
                    help="also run semmap with benches confirmed only once their points span at least this many "
                         "metres (a chair is not a bench; 0: no condition; crossed with the others)")
    ev.add_argument("--sweep-doorways", type=types.on_off_list, default=None, metavar="on,off",
                    help="also run semmap with door landmarks placed at the occupancy map's doorways (on) or "
                         "where their points are (off), crossed with the others")
    ev.add_argument("--sweep-miss-view-cos", type=types.cos_list, default=None, metavar="C1,C2,...",
                    help="also run semmap counting a miss (negative evidence) only when the landmark is seen from "
                         "within this cosine of the mean direction it was detected from (default 0.7; -1: from "
                         "anywhere; write --sweep-miss-view-cos=-1,0.7 when a list starts with a negative "
                         "value), crossed with the others")
    ev.add_argument("--weak-conf", type=types.score, default=None, metavar="C",
                    help="semmap is given each frame's detections from this score up to their class's threshold "
                         "as weak evidence: a confirmed landmark one lies on is not counted as missed (default: "
                         "engine.registration.config.WEAK_CONF, 0.2; 1: none)")
    ev.add_argument("--sweep-weak-conf", type=types.score_list, default=None, metavar="C1,C2,...",
                    help="also run semmap with each of these weak-evidence floors (1: none), crossed with the others")
    ev.add_argument("--sweep-policy", type=types.policy_change, action="append", default=None,
                    metavar="CLASS.FIELD=V1,V2,...",
                    help="also run semmap with one class's registrar policy field at each of these values, e.g. "
                         "rubbish_bin.max_length_m=0.6,0.9 or all.confirm_total=0,8 (all: every class; fields: "
                         "gate_m, max_length_m, depth_prior_m, min_length_m, confirm_total, apart_m), or "
                         "FIELD=V1,V2,... for a registrar field (class_conflict_overlap, class_conflict_ratio, "
                         "merge_overlap, miss_logodds, retire_logodds, min_visible_fraction); repeat the option to "
                         "cross several, crossed with the others")
    ev.add_argument("--no-doorways", action="store_true",
                    help="semmap places door landmarks where their points are, not at the doorway the "
                         "building's occupancy map shows (default: at the doorway)")
    ev.add_argument("--slices", default="off", metavar="GRIDxTILE",
                    help="the model also runs on GRIDxGRID overlapping tiles of TILE of each frame's side (e.g. 2x0.6, "
                         "1 + GRID^2 passes per frame; engine.detect.slicing), as SEMMAP_DETECTOR_SLICES does in the "
                         "service; default off")
    ev.add_argument("--overlapping-masks", action="store_true",
                    help="the model's masks of one class may share pixels, as ultralytics' do (default: each pixel "
                         "goes to the detection with the highest mask logit there, so two objects side by side "
                         "are not each seen with part of the other)")
    ev.add_argument("--errors", action="store_true",
                    help="list semmap's wrong landmarks and missed objects with their likeliest causes "
                         "(duplicate, misplaced, wrong class, a distractor, nothing there): counts printed, "
                         "each one with positions in the --json report under _errors")
    ev.add_argument("--cache", metavar="DIR",
                    help="keep each building's rendered frames and the model's detections here: the first run "
                         "writes them, later runs of the same buildings, noise, resolution and --frames read "
                         "them back and only map and score (a registrar change or sweep in a minute instead of "
                         "render + detect; about 0.13 MB per frame)")
    add_json(ev, "the report")
    ev.add_argument("--quiet", action="store_true", help="no progress bar")
    ev.set_defaults(func=cmd_eval)
