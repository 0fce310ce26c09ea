"""``semmap bench engine|ingest|query|sim|fleet``: benchmarks that print medians and ratios against a baseline run
in the same invocation, and write a JSON report (``--json``)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

from app.cli import args as types
from app.cli.args import add_json
from app.cli.output import write_json


def cmd_bench_engine(args: argparse.Namespace) -> int:
    from app.progress import Progress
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
        f"ratio engine/baseline {result['ratio_to_baseline']:.2f}\n"
        f"  {result['weak_per_frame']} weak detections a frame (clutter below the thresholds): "
        f"{result['weak_median_ms']:.2f} ms extracted near tracks only, {result['weak_extract_all_median_ms']:.2f} ms "
        f"all extracted (target <= {result['weak_target_ms']:.0f} ms)"
    )
    write_json(args.json, result)
    return 0


def cmd_bench_fleet(args: argparse.Namespace) -> int:
    from app import bench_fleet

    counts = list(args.replicas)
    if counts[0] != 1:
        counts = [1, *counts]  # the one-replica run is the baseline, measured in the same invocation
    try:
        report = bench_fleet.measure(
            counts, args.robots, args.maps, args.frames, args.seed, args.postgres, args.window, args.rate,
            args.db_latency_ms,
        )  # fmt: skip
    except Exception as exc:  # no PostgreSQL, a replica that would not start
        raise SystemExit(f"semmap: error: bench fleet: {exc}") from exc
    for r in report["runs"]:
        lat = r["latency_ms"]
        print(
            f"{r['replicas']} replica(s), {r['robots']} robots on {r['maps']} map(s), {r['frames_per_robot']} frames "
            f"each: {r['aggregate_fps']:.1f} frames/s aggregate (ratio to 1 replica {r['ratio_to_baseline']:.2f}); "
            f"server latency p50 {lat['p50']:.1f} ms p95 {lat['p95']:.1f} ms p99 {lat['p99']:.1f} ms; "
            f"dropped {r['dropped']}, rejected {r['rejected']}"
        )
    report["machine"] = {"cpus": os.cpu_count(), "load_1m": os.getloadavg()[0]}
    write_json(args.json, report)
    return 0


def cmd_bench_sim(args: argparse.Namespace) -> int:
    from engine.sim.bench import run_sim_bench

    r = run_sim_bench(args.frames, args.seed)
    print(
        f"simulator, building {r['building']}, {r['image'][0]}x{r['image'][1]} shaded, {r['frames_timed']} frames "
        f"(load {r['machine']['load_1m']:.1f} on {r['machine']['cpus']} CPUs)\n"
        f"  render median {r['render_median_ms']:.1f} ms ({r['render_frames_per_s']:.1f} frames/s); a robot's frame "
        f"(render, depth noise, 16UC1, TF) {r['robot_frame_median_ms']:.1f} ms -> {r['robot_frames_per_s']:.1f} "
        f"frames/s (target >= {r['target_frames_per_s']:.0f}: {'met' if r['meets_target'] else 'NOT met'})\n"
        f"  baseline ({r['baseline']}): median {r['baseline_median_ms']:.2f} ms; "
        f"ratio robot frame/baseline {r['ratio_to_baseline']:.2f}"
    )
    write_json(args.json, r)
    return 0


def cmd_bench_ingest(args: argparse.Namespace) -> int:
    from app import bench_ingest

    report: dict[str, Any] = {
        "frames": args.frames,
        "resolution": "640x480",
        "window": args.window,
        "depth_format": args.depth_format,
        "threads": args.threads,
        "spin": args.spin,
        "openblas_num_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
        "paths": {},
    }
    paths = ["oracle", "model"] if args.detector == "both" else [args.detector]
    for path in paths:
        env: dict[str, str] = {}
        detector = None
        if path == "model":
            from engine.detect.onnx_detector import default_model

            model = default_model() if args.model == "model" else Path(args.model)
            if not model.is_file():
                print(f"model path: skipped, no model at {model} (train and export one: semmap model --help)")
                report["paths"]["model"] = {"skipped": f"no model at {model}"}
                continue
            from app.detector import load

            detector = load(model, args.threads, spin=args.spin)
            env = {
                "SEMMAP_DETECTOR": str(model.resolve()),
                "SEMMAP_DETECTOR_THREADS": str(args.threads),
                "SEMMAP_DETECTOR_SPIN": "1" if args.spin else "0",
            }
        print(f"[{path}] rendering {args.frames} frames of building {args.seed} ...", flush=True)
        out = bench_ingest.measure(args.frames, args.seed, path == "oracle", args.depth_format, detector, env,
                                   args.window, args.repeat)  # fmt: skip
        report["paths"][path] = out
        base, runs, fps = out["engine_only"], out["service_runs"], out["service_fps_median"]
        best = runs[len(runs) // 2]
        stages = ", ".join(f"{k} {v:.1f}" for k, v in best["stage_ms_p50"].items())
        print(
            f"[{path}] service {fps:.1f} frames/s (median of {len(runs)}), server latency p50 "
            f"{best['server_latency_ms']['p50']:.1f} ms p95 {best['server_latency_ms']['p95']:.1f} ms, "
            f"round trip p50 {best['round_trip_ms']['p50']:.1f} ms; dropped {best['dropped']}\n"
            f"[{path}] per stage (ms, p50): {stages}\n"
            f"[{path}] baseline engine-only {base['fps']:.1f} frames/s (median {base['median_ms']:.1f} ms); "
            f"ratio service/engine {fps / base['fps']:.2f}"
        )
    write_json(args.json, report)
    return 0


def cmd_bench_query(args: argparse.Namespace) -> int:
    from engine.query.bench import bench_query

    result = bench_query(size=args.size, n_landmarks=args.landmarks, queries=args.queries, seed=args.seed)
    write_json(args.json, result)
    return 0


INGEST_DESCRIPTION = """\
The whole service path for one robot at 640x480, measured.

websocket -> msgpack -> decode (PNG-16 depth, JPEG colour, RLE masks) -> detect -> register ->
database -> ack. The server is `semmap serve` in its own process on loopback with a fresh SQLite
database; the robot side streams pre-encoded frames (so the client's encoding is not measured) with
a window of unacknowledged frames, i.e. as fast as the server sustains. The baseline, measured in the
same run on the same frames, is the engine alone in this process (decode + map_frame, no network,
no database): the ratio is what the service costs on top of the engine.
"""


def register(sub: Any) -> None:
    bench = sub.add_parser("bench", help="benchmarks (print medians and ratios, write JSON)")
    bench_sub = bench.add_subparsers(dest="bench", required=True, metavar="BENCH")
    be = bench_sub.add_parser(
        "engine", help="observation extraction + registration per 640x480 frame with 10 instances (one core)"
    )
    add_json(be)
    be.add_argument("--frames", type=int, default=30, help="distinct frames rendered (default 30)")
    be.add_argument("--rounds", type=int, default=10, help="passes over the frames, fresh registrar each (default 10)")
    be.add_argument("--quiet", action="store_true", help="no progress bar")
    be.set_defaults(func=cmd_bench_engine)

    bi = bench_sub.add_parser(
        "ingest",
        help="the whole service path for one robot at 640x480: frames/s, latency, time per stage",
        description=INGEST_DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    bi.add_argument("--frames", type=int, default=150, help="frames streamed per run (default 150)")
    bi.add_argument("--repeat", type=int, default=3, help="service runs (median reported; default 3)")
    bi.add_argument("--seed", type=int, default=1, help="building seed (default 1)")
    bi.add_argument("--detector", choices=["oracle", "model", "both"], default="both")
    bi.add_argument(
        "--model", default="model", help="ONNX model (default: the shipped MS-YOLO, INT8 or FP32 by the CPU's VNNI)"
    )
    bi.add_argument("--threads", type=int, default=1, help="onnxruntime threads for the model (default 1)")
    bi.add_argument("--spin", action="store_true", help="let the model's onnxruntime threads busy-wait")
    bi.add_argument("--window", type=int, default=4, help="unacknowledged frames allowed (default 4)")
    bi.add_argument("--depth-format", default="raw+zstd", choices=["raw+zstd", "raw+lz4", "raw", "png16"])
    add_json(bi, "the report")
    bi.set_defaults(func=cmd_bench_ingest)

    bq = bench_sub.add_parser(
        "query", help="nearest-landmark queries on a 500x500 grid with 1,000 landmarks: p50/p95, baseline, ratio"
    )
    bq.add_argument("--size", type=int, default=500, help="grid cells per side (default 500)")
    bq.add_argument("--landmarks", type=int, default=1000, help="landmarks (default 1000)")
    bq.add_argument("--queries", type=int, default=200, help="timed queries (default 200)")
    bq.add_argument("--seed", type=int, default=0)
    add_json(bq)
    bq.set_defaults(func=cmd_bench_query)

    bf = bench_sub.add_parser(
        "fleet",
        help="replicas on one PostgreSQL database: frames/s, latency p50/p95/p99, drops (1 replica: baseline)",
        description="Start real `semmap serve` replicas on loopback against a fresh PostgreSQL database per run and "
        "stream recorded 640x480 frames (edge detections) from M robots to K maps, robot i through replica i mod N. "
        "Each replica count in --replicas is one run; a one-replica run comes first as the baseline.",
    )
    bf.add_argument(
        "--replicas",
        type=types.robot_counts,
        default=(1, 2),
        metavar="N[,N...]",
        help="replica counts, comma-separated (default 1,2)",
    )
    bf.add_argument("--robots", type=int, default=4, help="robots streaming at once (default 4)")
    bf.add_argument("--maps", type=int, default=1, help="maps the robots are spread over (default 1)")
    bf.add_argument("--frames", type=int, default=100, help="frames each robot streams (default 100)")
    bf.add_argument("--rate", type=float, default=None, help="frames/s per robot (default: as fast as acks allow)")
    bf.add_argument("--window", type=int, default=4, help="unacknowledged frames per robot (default 4)")
    bf.add_argument("--seed", type=int, default=1, help="building seed (default 1)")
    bf.add_argument(
        "--db-latency-ms",
        type=float,
        default=0.0,
        help="add this long to each frame's database write, as a database across a network would (default 0)",
    )
    bf.add_argument(
        "--postgres",
        default=os.environ.get("SEMMAP_BENCH_POSTGRES", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres"),
        help="a PostgreSQL URL whose user may create databases (each run gets a fresh one, dropped after)",
    )
    add_json(bf)
    bf.set_defaults(func=cmd_bench_fleet)

    bs = bench_sub.add_parser("sim", help="the simulator's frame rate at 640x480 with shading (render, robot frame)")
    bs.add_argument("--frames", type=int, default=60, help="views along the patrol (default 60)")
    bs.add_argument("--seed", type=int, default=1, help="building seed (default 1)")
    add_json(bs)
    bs.set_defaults(func=cmd_bench_sim)
