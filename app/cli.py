"""The ``semmap`` command line."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from app.progress import Progress
from engine.classes import CLASSES

_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_FIXTURES = _ROOT.parent / "shared" / "fixtures"


def _write_json(path: str | None, payload: Any) -> None:
    if path:
        p = Path(path)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(payload, indent=2) + "\n")
        print(f"wrote {p}")


def _landmark_dict(lm: Any) -> dict[str, Any]:
    fp = lm.footprint
    return {
        "id": lm.id,
        "class": lm.class_name,
        "state": lm.state.value,
        "footprint": {"cx": fp.cx, "cy": fp.cy, "length": fp.length, "width": fp.width, "yaw": fp.yaw},
        "z_min": lm.z_min,
        "z_max": lm.z_max,
        "confidence": lm.confidence,
        "n_observations": lm.n_observations,
    }


# ---------------------------------------------------------------------------- bench
def cmd_bench_engine(args: argparse.Namespace) -> int:
    from engine.bench import run_engine_bench

    progress = Progress("render frames", args.frames, enabled=not args.quiet)
    result = run_engine_bench(args.frames, args.rounds, progress)
    print(
        f"engine (extract + register, 640x480, {result['instances_per_frame_median']:.0f} instances/frame, "
        f"one core, {result['frames_timed']} frames timed)\n"
        f"  median {result['median_ms']:.2f} ms  p95 {result['p95_ms']:.2f} ms  "
        f"-> {result['frames_per_s']:.0f} frames/s (target >= {result['target_frames_per_s']:.0f}: "
        f"{'met' if result['meets_target'] else 'NOT met'})\n"
        f"  stages: extract {result['extract_median_ms']:.2f} ms, register {result['register_median_ms']:.2f} ms "
        f"(p95 {result['register_p95_ms']:.2f}); register with the corridor's map (doors at its doorways) "
        f"{result['register_with_doorways_median_ms']:.2f} ms (p95 {result['register_with_doorways_p95_ms']:.2f})\n"
        f"  baseline ({result['baseline']}): median {result['baseline_median_ms']:.2f} ms; "
        f"ratio engine/baseline {result['ratio_to_baseline']:.2f}"
    )
    _write_json(args.json, result)
    return 0


# ---------------------------------------------------------------------------- import paper
def cmd_import_paper(args: argparse.Namespace) -> int:
    from engine.io import compare_with_paper, load_paper_markers, load_paper_rectangles, register_markers
    from engine.occupancy import OccupancyMap

    folder = Path(args.folder)
    grid = OccupancyMap.load(folder / "map.yaml")
    counts = grid.counts()
    print(
        f"map {folder / 'map.yaml'}: {grid.width}x{grid.height} cells @ {grid.resolution} m, origin {grid.origin}, "
        f"free {counts['free']}, occupied {counts['occupied']}, unknown {counts['unknown']}"
    )
    paper = load_paper_rectangles(folder / "semantic_rectangles.yaml")
    points = load_paper_markers(folder / "semantic_markers.yaml")
    reg, stats = register_markers(points, args.points_per_observation)
    ours = reg.landmarks()
    print(
        f"raw points {stats['raw_points']} -> {stats['observations']} observations "
        f"({args.points_per_observation} consecutive points each; rejected {stats['rejected'] or 'none'}) "
        f"-> {stats['landmarks']} landmarks (paper: {len(paper)}); RER {stats['rer']:.3f}"
    )
    rows = compare_with_paper(ours, paper)
    print(f"{'paper':<18} {'class':<18} {'semmap id':>9} {'centre dist m':>14} {'footprint IoU':>14}")
    for r in rows:
        sid = r.get("semmap_id", "-")
        dist = f"{r['centre_distance_m']:.3f}" if "centre_distance_m" in r else "-"
        iou = f"{r['footprint_iou']:.3f}" if "footprint_iou" in r else "-"
        print(f"{r['paper_label']:<18} {r['class']:<18} {sid!s:>9} {dist:>14} {iou:>14}")
    unmatched = len(ours) - sum(1 for r in rows if "semmap_id" in r)
    if unmatched:
        print(f"{unmatched} semmap landmark(s) have no paper counterpart")
    result = {"map": counts, "stats": stats, "comparison": rows, "landmarks": [_landmark_dict(lm) for lm in ours]}
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        grid.save(out / "map")
        (out / "registrar_state.json").write_text(json.dumps(reg.export_state()) + "\n")
        _write_json(str(out / "landmarks.json"), result)
    _write_json(args.json, result)
    return 0


# ---------------------------------------------------------------------------- rgbd folder
def cmd_rgbd(args: argparse.Namespace) -> int:
    import numpy as np

    from engine.consistency import cloud_agreement
    from engine.io import load_rgbd_folder
    from engine.occupancy import GridConfig, LogOddsGrid
    from engine.transforms import transform_from_xyz_rpy, transform_points

    K, frames_iter = load_rgbd_folder(args.folder)
    frames = list(frames_iter)
    up_rotation = {"z": (0.0, 0.0), "y": (math.pi / 2, 0.0), "-y": (-math.pi / 2, 0.0)}[args.up]
    T_map_world = transform_from_xyz_rpy(0, 0, 0, up_rotation[0], up_rotation[1], 0.0)
    poses = [T_map_world @ f.T_world_camera for f in frames]
    clouds = [transform_points(T, K.backproject_image(f.depth_m, 4)) for T, f in zip(poses, frames, strict=True)]
    floor = float(np.percentile(np.concatenate(clouds)[:, 2], 1)) if args.floor_z is None else args.floor_z
    shift = np.eye(4)
    shift[2, 3] = -floor
    poses = [shift @ T for T in poses]
    clouds = [c - [0.0, 0.0, floor] for c in clouds]
    print(f"{len(frames)} frames from {args.folder} ({K.width}x{K.height}, fx={K.fx}); floor at z={floor:.3f} m")
    report: dict[str, Any] = {"frames": len(frames), "floor_z": floor, "pairs": []}
    for i in range(len(frames) - 1):
        a = cloud_agreement(clouds[i], K, frames[i + 1].depth_m, poses[i + 1])
        report["pairs"].append(
            {"a": i, "b": i + 1, "overlap": a.overlap_fraction, "median_nn_m": a.median_m, "p90_nn_m": a.p90_m}
        )
        print(
            f"  frames {i}->{i + 1}: overlap {a.overlap_fraction:.1%}, nearest-neighbour median "
            f"{a.median_m * 1000:.1f} mm, p90 {a.p90_m * 1000:.1f} mm"
        )
    grid = LogOddsGrid(GridConfig(resolution=args.resolution, max_range_m=6.0))
    progress = Progress("occupancy", len(frames))
    for k, (T, f) in enumerate(zip(poses, frames, strict=True)):
        grid.integrate(f.depth_m, K, T)
        progress(k + 1)
    occ = grid.to_occupancy_map()
    report["occupancy"] = occ.counts()
    print(f"occupancy grid {occ.width}x{occ.height} @ {occ.resolution} m: {occ.counts()}")
    if args.out:
        out = Path(args.out)
        path = occ.save(out / "map")
        print(f"wrote {path}")
        _write_json(str(out / "report.json"), report)
    return 0


# ---------------------------------------------------------------------------- eval
def _confirm(text: str) -> tuple[int, int]:
    from engine.registration.config import parse_confirm_rule

    try:
        return parse_confirm_rule(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"{e} (matched in N of the last M frames)") from None


def _confirm_list(text: str) -> tuple[tuple[int, int], ...]:
    return tuple(_confirm(v.strip()) for v in text.split(",") if v.strip())


def _numbers(text: str, ok: Callable[[float], bool], what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        values = ()
    if not values or not all(ok(v) for v in values):
        raise argparse.ArgumentTypeError(f"expected comma-separated {what}, got {text!r}")
    return values


def _float_list(text: str) -> tuple[float, ...]:
    return _numbers(text, lambda v: v > 0, "positive numbers")


def _nonneg_list(text: str) -> tuple[float, ...]:
    return _numbers(text, lambda v: v >= 0, "numbers >= 0")


def _cos_list(text: str) -> tuple[float, ...]:
    return _numbers(text, lambda v: -1.0 <= v < 1.0, "cosines in [-1, 1)")


def _policy_change(text: str) -> list[tuple[str, str, float]]:
    from engine.errors import InputError
    from engine.eval.harness import parse_policy_change

    try:
        return parse_policy_change(text)
    except InputError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _score(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"expected one score in [0, 1], got {text!r}")
    return value


def _conf_list(text: str) -> tuple[float, ...]:
    return _numbers(text, lambda v: 0.0 <= v <= 1.0, "scores in [0, 1]")


def _on_off_list(text: str) -> tuple[bool, ...]:
    words = [w.strip().lower() for w in text.split(",") if w.strip()]
    if not words or any(w not in ("on", "off") for w in words) or len(set(words)) != len(words):
        raise argparse.ArgumentTypeError(f"expected on, off or on,off, got {text!r}")
    return tuple(w == "on" for w in words)


def _int_list(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one seed")
    return values


def _counts(text: str, lo: int, hi: int) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not values or any(not lo <= v <= hi for v in values):
        raise argparse.ArgumentTypeError(f"expected integers from {lo} to {hi}, got {text!r}")
    return values


def _robot_counts(text: str) -> tuple[int, ...]:
    return _counts(text, 1, 64)


def _frame_steps(text: str) -> tuple[int, ...]:
    return _counts(text, 1, 100)


def _resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, e.g. 320x240, got {text!r}") from None
    if w < 64 or h < 48 or w * 3 != h * 4:
        raise argparse.ArgumentTypeError(f"resolution must be 4:3 and at least 64x48, got {text!r}")
    return w, h


def _conf_text(run: dict[str, Any]) -> str:
    per = run.get("class_conf") or {}
    rules = run.get("class_confirm") or {}
    weak = run.get("weak_conf")
    return (f"{run['conf']:.2f}" + "".join(f", {c} {v:.2f}" for c, v in per.items())
            + ("; semmap's tuned rules " + ", ".join(f"{c} {r}" for c, r in rules.items()) if rules else "")
            + (f"; weak evidence from {weak:g}" if weak is not None and weak < 1 and run["detector"] != "oracle"
               else ""))


SELECT_RULES = ("peak", "smooth")


def best_per_class(report: dict[str, Any], variants: Any, select: str = "peak") -> dict[str, tuple[str, float]]:
    """For each class, the sweep variant with the highest F1 (ties: higher precision, then the higher threshold,
    which keeps fewer stray detections, then the earlier one).

    ``select="smooth"`` first scores each variant by the mean F1 of itself and its neighbours on the threshold
    grid (the variants that differ from it only in threshold: the next lower and the next higher one, where they
    exist), then breaks ties as above. A threshold inside a plateau of high F1 then beats one at its edge, and a
    lone spike (one more landmark at one threshold) beats nothing: on few tuning buildings the highest threshold
    that still maps every object tends to miss some on others."""
    if select not in SELECT_RULES:
        raise ValueError(f"select must be one of {SELECT_RULES}, not {select!r}")
    run = report.get("_run", {})
    own = (run.get("class_conf") or {}, float(run.get("conf") or 0.0))  # what a variant without a threshold ran at
    out: dict[str, tuple[str, float]] = {}
    for cls in CLASSES:
        rows = [
            (v, v.conf if v.conf is not None else own[0].get(cls, own[1]), report[v.name]["per_class"].get(cls))
            for v in variants
        ]
        scored = [(v, c, r) for v, c, r in rows if r and r["gt_objects"]]
        if not scored:
            continue
        smooth = {v.name: r["f1"] for v, _c, r in scored}
        if select == "smooth":
            lines: dict[Any, list[tuple[float, float]]] = {}
            for v, c, r in scored:
                lines.setdefault(replace(v, conf=None), []).append((c, r["f1"]))
            for v, c, _r in scored:
                line = sorted(lines[replace(v, conf=None)])
                i = [lc for lc, _f in line].index(c)
                window = line[max(i - 1, 0) : i + 2]
                smooth[v.name] = sum(f for _c, f in window) / len(window)
        v, _c, r = max(scored, key=lambda vcr: (round(smooth[vcr[0].name], 9), vcr[2]["f1"], vcr[2]["precision"],
                                                 vcr[1]))  # fmt: skip
        out[cls] = (v.name, r["f1"])
    return out


def format_causes(causes: dict[str, dict[str, dict[str, int]]]) -> str:
    """``--errors``' counts: per class, semmap's wrong landmarks and missed objects by cause."""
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


def cmd_eval(args: argparse.Namespace) -> int:
    from engine.detect.slicing import Slicing
    from engine.eval import EvalConfig, Variant, evaluate, format_table
    from engine.io import compare_with_paper, load_paper_markers, load_paper_rectangles, register_markers
    from engine.registration.config import WEAK_CONF

    methods = tuple(m.strip() for m in args.method.split(",") if m.strip())
    noises = [n.strip() for n in args.noise.split(",") if n.strip()]
    w, h = args.resolution
    full: dict[str, Any] = {}
    sweep = []
    # Each --sweep-policy is one more dimension, crossed with the others.
    policies: list[tuple[tuple[str, str, float], ...]] = [()]
    for values in args.sweep_policy or []:
        policies = [(*p, v) for p in policies for v in values]
    variants = tuple(
        Variant(
            conf=c, confirm=nm, gate_m=g, door_min_m=d, bench_min_m=b, doorways=dw, miss_view_cos=mv, weak_conf=wk,
            policy=pol,
        )
        for c in (args.sweep_conf or (None,))
        for nm in (args.sweep_confirm or (None,))
        for g in (args.sweep_gate or (None,))
        for d in (args.sweep_door_min or (None,))
        for b in (args.sweep_bench_min or (None,))
        for dw in (args.sweep_doorways or (None,))
        for mv in (args.sweep_miss_view_cos or (None,))
        for wk in (args.sweep_weak_conf or (None,))
        for pol in policies
        if args.sweep_conf or args.sweep_confirm or args.sweep_gate or args.sweep_door_min or args.sweep_bench_min
        or args.sweep_doorways or args.sweep_miss_view_cos or args.sweep_weak_conf or args.sweep_policy
    )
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
            f"{f' sliced {cfg.slicing.spec}' if cfg.slicing else ''} (conf {_conf_text(run)}), "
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
            print("sweep (semmap, all classes), best F1 first:")
            print(f"{'variant':<22}{'P':>7}{'R':>7}{'F1':>7}{'lm':>5}{'gt':>5}")
            for name in sorted((v.name for v in variants), key=lambda n: -report[n]["overall"]["f1"]):
                o = report[name]["overall"]
                print(f"{name:<22}{o['precision']:>7.3f}{o['recall']:>7.3f}{o['f1']:>7.3f}"
                      f"{o['landmarks']:>5}{o['gt_objects']:>5}")
            best = best_per_class(report, variants)
            if best:
                print("best variant per class (F1, then precision, then the higher threshold; the registrar maps each "
                      "class on its own):")
                for cls, (name, f1) in best.items():
                    print(f"  {cls:<18} {name:<22} F1 {f1:.3f}")
                report["_sweep_best_per_class"] = {c: n for c, (n, _f) in best.items()}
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
    _write_json(args.json, payload)
    return 0


# ---------------------------------------------------------------------------- sim
def cmd_sim_record(args: argparse.Namespace) -> int:
    from engine.sim import RobotConfig, generate_world, make_run, noise_preset
    from engine.sim.sequence import record

    w, h = args.resolution
    world = generate_world(args.seed)
    run = make_run(world, RobotConfig(width=w, height=h), noise_preset(args.noise), args.seed)
    total = run.n_frames if args.frames is None else min(run.n_frames, args.frames)
    print(
        f"building {args.seed}: {world.width:.1f} x {world.height:.1f} m, {len(world.ground_truth())} objects, "
        f"patrol {run.stamps_ns[-1] / 1e9:.0f} s -> {total} frames at {w}x{h}, noise {args.noise!r}"
    )
    record(run, args.out, args.noise, total, color=not args.no_color, progress=Progress("record", total))
    print(f"wrote {args.out}")
    return 0


def cmd_sim_replay(args: argparse.Namespace) -> int:
    from engine.eval import EvalConfig, format_table
    from engine.eval.harness import replay_building
    from engine.eval.metrics import public

    methods = tuple(m.strip() for m in args.method.split(",") if m.strip())
    result = replay_building(args.sequence, EvalConfig(seeds=(0,), methods=methods, workers=1))
    report = {
        m: {"overall": public(v["overall"]), "per_class": {c: public(x) for c, x in v["per_class"].items()}}
        for m, v in result["methods"].items()
    }
    print(f"{args.sequence}: {result['frames']} frames replayed in {result['seconds']:.1f} s (no rendering)")
    print(format_table(report, methods))
    _write_json(args.json, report)
    return 0


def cmd_sim_dataset(args: argparse.Namespace) -> int:
    from engine.sim.dataset import export_yolo_seg

    w, h = args.resolution
    manifest = export_yolo_seg(
        args.out, args.images, args.val_fraction, args.images_per_building, args.first_seed, w, h,
        progress=Progress("render", args.images),
    )  # fmt: skip
    print(
        f"wrote {manifest['images']} images to {args.out}: train {manifest['splits']['train']['images']} "
        f"(buildings {manifest['splits']['train']['building_seeds']}), val {manifest['splits']['val']['images']} "
        f"(buildings {manifest['splits']['val']['building_seeds']}); instances {manifest['instances']}"
    )
    return 0


# ---------------------------------------------------------------------------- map info
def cmd_map_info(args: argparse.Namespace) -> int:
    from engine.occupancy import OccupancyMap

    m = OccupancyMap.load(args.yaml)
    info = {
        "width": m.width,
        "height": m.height,
        "resolution": m.resolution,
        "origin": list(m.origin),
        "size_m": [m.width * m.resolution, m.height * m.resolution],
        "cells": m.counts(),
    }
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        print(
            f"{args.yaml}: {m.width}x{m.height} cells @ {m.resolution} m "
            f"({info['size_m'][0]:.2f} x {info['size_m'][1]:.2f} m), origin {m.origin}; cells {info['cells']}"
        )
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="semmap",
        description="semmap: semantic landmark maps for indoor service robots.",
    )
    parser.add_argument("--version", action="version", version="semmap 0.1.0")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    bench = sub.add_parser("bench", help="benchmarks (print medians and ratios, write JSON)")
    bench_sub = bench.add_subparsers(dest="bench", required=True, metavar="BENCH")
    be = bench_sub.add_parser(
        "engine", help="observation extraction + registration per 640x480 frame with 10 instances (one core)"
    )
    be.add_argument("--json", metavar="PATH", help="write the result as JSON here")
    be.add_argument("--frames", type=int, default=30, help="distinct frames rendered (default 30)")
    be.add_argument("--rounds", type=int, default=10, help="passes over the frames, fresh registrar each (default 10)")
    be.add_argument("--quiet", action="store_true", help="no progress bar")
    be.set_defaults(func=cmd_bench_engine)
    from app.bench_ingest import add_bench_ingest
    from app.cli_service import cmd_bench_query

    add_bench_ingest(bench_sub)
    bq = bench_sub.add_parser(
        "query", help="nearest-landmark queries on a 500x500 grid with 1,000 landmarks: p50/p95, baseline, ratio"
    )
    bq.add_argument("--size", type=int, default=500, help="grid cells per side (default 500)")
    bq.add_argument("--landmarks", type=int, default=1000, help="landmarks (default 1000)")
    bq.add_argument("--queries", type=int, default=200, help="timed queries (default 200)")
    bq.add_argument("--seed", type=int, default=0)
    bq.add_argument("--json", metavar="PATH", help="write the result as JSON here")
    bq.set_defaults(func=cmd_bench_query)

    imp = sub.add_parser("import", help="import landmarks and maps from other systems")
    imp_sub = imp.add_subparsers(dest="source", required=True, metavar="SOURCE")
    ip = imp_sub.add_parser(
        "paper",
        help="the source paper's saved map folder: map.yaml, semantic_rectangles.yaml, semantic_markers.yaml",
        description="Load the paper's occupancy map and 6 landmarks, register its 610 raw points with semmap's "
        "registrar, and compare the result with the paper's landmarks.",
    )
    ip.add_argument(
        "folder",
        nargs="?",
        default=str(DEFAULT_FIXTURES / "paper-map1"),
        help="map folder (default: ../shared/fixtures/paper-map1)",
    )
    ip.add_argument("--out", metavar="DIR", help="write map.yaml/.pgm, landmarks.json, registrar_state.json here")
    ip.add_argument("--json", metavar="PATH", help="write the comparison as JSON here")
    ip.add_argument(
        "--points-per-observation", type=int, default=10, help="consecutive raw points per observation (default 10)"
    )
    ip.set_defaults(func=cmd_import_paper)

    rg = sub.add_parser(
        "rgbd",
        help="an Open3D-style RGB-D folder: check pose consistency, build an occupancy grid",
        description="Back-project every frame with its trajectory pose, report how well consecutive frames agree, "
        "and build a log-odds occupancy grid saved as map_server files.",
    )
    rg.add_argument(
        "folder", nargs="?", default=str(DEFAULT_FIXTURES / "redwood-rgbd"), help="folder (default: redwood fixture)"
    )
    rg.add_argument("--out", metavar="DIR", help="write map.yaml/.pgm and report.json here")
    rg.add_argument(
        "--up", choices=["z", "y", "-y"], default="y", help="world axis that points up (Open3D/Redwood: y; ROS: z)"
    )
    rg.add_argument("--floor-z", type=float, default=None, help="floor height in the world (default: 1st percentile)")
    rg.add_argument("--resolution", type=float, default=0.05, help="grid cell size in metres (default 0.05)")
    rg.set_defaults(func=cmd_rgbd)

    ev = sub.add_parser(
        "eval",
        help="score semmap and baselines against ground truth in simulated buildings",
        description="Drive the simulated robot through one generated building per seed, detect, map with every "
        "method, and score against ground truth (one-to-one matching, same class, centroid within 0.5 m).",
    )
    ev.add_argument("--seeds", type=_int_list, default=(1, 2, 3, 4, 5), help="building seeds (default 1,2,3,4,5)")
    ev.add_argument(
        "--detector",
        default="oracle",
        help="oracle (ground-truth masks + detector noise), model (the shipped MS-YOLO: INT8, or FP32 on a CPU "
        "without VNNI) or PATH.onnx",
    )
    ev.add_argument("--method", default="semmap,paper,naive,distance", help="comma list of semmap,paper,naive,distance")
    ev.add_argument("--noise", default="default", help="preset(s): none, default, harsh (comma list = sweep)")
    ev.add_argument("--resolution", type=_resolution, default=(320, 240), help="render size (default 320x240)")
    ev.add_argument("--frames", type=int, default=None, help="at most this many frames per building")
    ev.add_argument("--robots", type=_robot_counts, default=(1,), metavar="K[,K...]",
                    help="K robots map each building at once: the patrol is cut into K stretches driven together, "
                    "their frames interleaved by stamp into one map (default 1; a list runs each, e.g. 1,2,4)")
    ev.add_argument("--every", type=_frame_steps, default=(1,), metavar="K[,K...]",
                    help="keep every K-th frame: the 10 Hz camera at 10/K Hz (default 1; a list runs each, "
                    "e.g. 1,2,5 for 10, 5 and 2 Hz)")
    ev.add_argument("--workers", type=int, default=2, help="buildings mapped in parallel (default 2)")
    ev.add_argument("--conf", type=float, default=None,
                    help="detector confidence threshold for every class (default: the model's tuned "
                         "semmap_conf, else 0.25; the oracle's detections are all kept)")
    ev.add_argument("--confirm", type=_confirm, default=None, metavar="N/M",
                    help="semmap's confirmation rule for every class: matched in N of the last M frames "
                         "(default: the model's tuned semmap_confirm rules, else the per-class defaults, 3/5)")
    ev.add_argument("--sweep-conf", type=_conf_list, default=None, metavar="C1,C2,...",
                    help="also run semmap at each of these thresholds on the same frames (a tuning sweep)")
    ev.add_argument("--sweep-confirm", type=_confirm_list, default=None, metavar="N/M,...",
                    help="also run semmap with each of these confirmation rules (crossed with --sweep-conf)")
    ev.add_argument("--sweep-gate", type=_float_list, default=None, metavar="M1,M2,...",
                    help="also run semmap with each of these association gates in metres (crossed with the others)")
    ev.add_argument("--sweep-door-min", type=_nonneg_list, default=None, metavar="M1,M2,...",
                    help="also run semmap with doors confirmed only once their points span at least this many "
                         "metres (0: no condition; crossed with the others)")
    ev.add_argument("--sweep-bench-min", type=_nonneg_list, default=None, metavar="M1,M2,...",
                    help="also run semmap with benches confirmed only once their points span at least this many "
                         "metres (a chair is not a bench; 0: no condition; crossed with the others)")
    ev.add_argument("--sweep-doorways", type=_on_off_list, default=None, metavar="on,off",
                    help="also run semmap with door landmarks placed at the occupancy map's doorways (on) or "
                         "where their points are (off), crossed with the others")
    ev.add_argument("--sweep-miss-view-cos", type=_cos_list, default=None, metavar="C1,C2,...",
                    help="also run semmap counting a miss (negative evidence) only when the landmark is seen from "
                         "within this cosine of the mean direction it was detected from (default 0.7; -1: from "
                         "anywhere; write --sweep-miss-view-cos=-1,0.7 when a list starts with a negative "
                         "value), crossed with the others")
    ev.add_argument("--weak-conf", type=_score, default=None, metavar="C",
                    help="semmap is given each frame's detections from this score up to their class's threshold "
                         "as weak evidence: a confirmed landmark one lies on is not counted as missed (default: "
                         "engine.registration.config.WEAK_CONF, 0.2; 1: none)")
    ev.add_argument("--sweep-weak-conf", type=_conf_list, default=None, metavar="C1,C2,...",
                    help="also run semmap with each of these weak-evidence floors (1: none), crossed with the others")
    ev.add_argument("--sweep-policy", type=_policy_change, action="append", default=None,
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
    ev.add_argument("--json", metavar="PATH", help="write the report as JSON here")
    ev.add_argument("--quiet", action="store_true", help="no progress bar")
    ev.set_defaults(func=cmd_eval)

    sim = sub.add_parser("sim", help="the simulator: record runs, replay them, export training data")
    sim_sub = sim.add_subparsers(dest="sim_command", required=True, metavar="ACTION")
    sr = sim_sub.add_parser("record", help="render one building's patrol to a replayable directory")
    sr.add_argument("--seed", type=int, default=1, help="building seed (default 1)")
    sr.add_argument("--out", required=True, metavar="DIR", help="new directory for the sequence")
    sr.add_argument("--frames", type=int, default=None, help="at most this many frames")
    sr.add_argument("--noise", default="default", help="none, default or harsh (default: default)")
    sr.add_argument("--resolution", type=_resolution, default=(640, 480), help="image size (default 640x480)")
    sr.add_argument("--no-color", action="store_true", help="store depth and instance ids only (smaller)")
    sr.set_defaults(func=cmd_sim_record)
    sp = sim_sub.add_parser("replay", help="map a recorded sequence with every method and score it")
    sp.add_argument("sequence", metavar="DIR")
    sp.add_argument("--method", default="semmap,paper,naive,distance")
    sp.add_argument("--json", metavar="PATH")
    sp.set_defaults(func=cmd_sim_replay)
    sd = sim_sub.add_parser("dataset", help="write an Ultralytics YOLO-seg dataset (split by building)")
    sd.add_argument("--out", required=True, metavar="DIR")
    sd.add_argument("--images", type=int, required=True, help="number of images")
    sd.add_argument("--val-fraction", type=float, default=0.2, help="share of images from validation buildings")
    sd.add_argument("--images-per-building", type=int, default=60)
    sd.add_argument("--first-seed", type=int, default=1000, help="buildings are seeds first-seed, first-seed+1, ...")
    sd.add_argument("--resolution", type=_resolution, default=(640, 480))
    sd.set_defaults(func=cmd_sim_dataset)

    mp = sub.add_parser("map", help="occupancy map files")
    mp_sub = mp.add_subparsers(dest="map_command", required=True, metavar="ACTION")
    mi = mp_sub.add_parser("info", help="size, origin and cell counts of a map_server YAML")
    mi.add_argument("yaml")
    mi.add_argument("--json", action="store_true")
    mi.set_defaults(func=cmd_map_info)
    from app.cli_service import cmd_map_import

    mim = mp_sub.add_parser(
        "import",
        help="put a map_server map (and optionally another system's landmarks) into the database",
        description="Store MAP.yaml's occupancy grid as map NAME in the database named by SEMMAP_DATABASE_URL (a "
        "re-import replaces the grid); --landmarks adds the landmarks of a semantic_rectangles.yaml (the source "
        "paper's layout) to a map that has none.",
    )
    mim.add_argument("yaml", help="map_server YAML")
    mim.add_argument("--name", required=True, help="map name")
    mim.add_argument("--landmarks", default=None, metavar="RECTANGLES.yaml", help="semantic_rectangles.yaml")
    mim.add_argument("--description", default="")
    mim.add_argument("--database-url", default=None)
    mim.set_defaults(func=cmd_map_import)

    from app.cli_model import add_model_commands
    from app.cli_ros import add_ros_commands
    from app.cli_service import add_service_commands

    add_model_commands(sub)
    add_service_commands(sub)
    add_ros_commands(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from engine.errors import SemmapError

    try:
        return int(args.func(args))
    except SemmapError as exc:
        print(f"semmap: error: {exc}", file=sys.stderr)
        return 2
    except FileNotFoundError as exc:
        print(f"semmap: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("semmap: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
