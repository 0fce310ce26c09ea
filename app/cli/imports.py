"""``semmap import paper`` and ``semmap rgbd``: other systems' data (the source paper's saved map, an Open3D-style
RGB-D folder) read, re-registered or checked, and written as semmap's files."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from app.cli.args import DEFAULT_FIXTURES, add_json
from app.cli.output import landmark_dict, write_json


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
    result = {"map": counts, "stats": stats, "comparison": rows, "landmarks": [landmark_dict(lm) for lm in ours]}
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        grid.save(out / "map")
        (out / "registrar_state.json").write_text(json.dumps(reg.export_state()) + "\n")
        write_json(str(out / "landmarks.json"), result)
    write_json(args.json, result)
    return 0


def cmd_rgbd(args: argparse.Namespace) -> int:
    from app.progress import Progress
    from engine.consistency import check_rgbd_sequence
    from engine.io import load_rgbd_folder

    K, frames_iter = load_rgbd_folder(args.folder)
    frames = list(frames_iter)
    check = check_rgbd_sequence(
        K, frames, args.up, args.floor_z, args.resolution, progress=Progress("occupancy", len(frames))
    )
    print(
        f"{len(frames)} frames from {args.folder} ({K.width}x{K.height}, fx={K.fx}); floor at z={check.floor_z:.3f} m"
    )
    report: dict[str, Any] = {"frames": len(frames), "floor_z": check.floor_z, "pairs": []}
    for i, a in enumerate(check.pairs):
        report["pairs"].append(
            {"a": i, "b": i + 1, "overlap": a.overlap_fraction, "median_nn_m": a.median_m, "p90_nn_m": a.p90_m}
        )
        print(
            f"  frames {i}->{i + 1}: overlap {a.overlap_fraction:.1%}, nearest-neighbour median "
            f"{a.median_m * 1000:.1f} mm, p90 {a.p90_m * 1000:.1f} mm"
        )
    occ = check.occupancy
    report["occupancy"] = occ.counts()
    print(f"occupancy grid {occ.width}x{occ.height} @ {occ.resolution} m: {occ.counts()}")
    if args.out:
        out = Path(args.out)
        path = occ.save(out / "map")
        print(f"wrote {path}")
        write_json(str(out / "report.json"), report)
    return 0


def register(sub: Any) -> None:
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
    add_json(ip, "the comparison")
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
