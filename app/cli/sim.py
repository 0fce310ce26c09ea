"""``semmap sim record|replay|dataset``: the simulator's patrols rendered to replayable directories, replayed and
scored without rendering, and exported as a YOLO-seg training set (``engine.sim``)."""

from __future__ import annotations

import argparse
from typing import Any

from app.cli import args as types
from app.cli.args import add_json
from app.cli.output import write_json


def cmd_sim_record(args: argparse.Namespace) -> int:
    from app.progress import Progress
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
    write_json(args.json, report)
    return 0


def cmd_sim_dataset(args: argparse.Namespace) -> int:
    from app.progress import Progress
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


def register(sub: Any) -> None:
    sim = sub.add_parser("sim", help="the simulator: record runs, replay them, export training data")
    sim_sub = sim.add_subparsers(dest="sim_command", required=True, metavar="ACTION")
    sr = sim_sub.add_parser("record", help="render one building's patrol to a replayable directory")
    sr.add_argument("--seed", type=int, default=1, help="building seed (default 1)")
    sr.add_argument("--out", required=True, metavar="DIR", help="new directory for the sequence")
    sr.add_argument("--frames", type=int, default=None, help="at most this many frames")
    sr.add_argument("--noise", default="default", help="none, default or harsh (default: default)")
    sr.add_argument("--resolution", type=types.resolution, default=(640, 480), metavar="WxH",
                    help="image size (default 640x480)")  # fmt: skip
    sr.add_argument("--no-color", action="store_true", help="store depth and instance ids only (smaller)")
    sr.set_defaults(func=cmd_sim_record)
    sp = sim_sub.add_parser("replay", help="map a recorded sequence with every method and score it")
    sp.add_argument("sequence", metavar="DIR")
    sp.add_argument("--method", default="semmap,paper,naive,distance")
    add_json(sp, "the scores")
    sp.set_defaults(func=cmd_sim_replay)
    sd = sim_sub.add_parser("dataset", help="write an Ultralytics YOLO-seg dataset (split by building)")
    sd.add_argument("--out", required=True, metavar="DIR")
    sd.add_argument("--images", type=int, required=True, help="number of images")
    sd.add_argument("--val-fraction", type=float, default=0.2, help="share of images from validation buildings")
    sd.add_argument("--images-per-building", type=int, default=60)
    sd.add_argument("--first-seed", type=int, default=1000, help="buildings are seeds first-seed, first-seed+1, ...")
    sd.add_argument("--resolution", type=types.resolution, default=(640, 480), metavar="WxH",
                    help="image size (default 640x480)")  # fmt: skip
    sd.set_defaults(func=cmd_sim_dataset)
