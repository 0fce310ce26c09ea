"""``semmap model autolabel`` (registered by ``app.cli.model``): a map's verified landmarks projected into a
recording's frames, as a YOLO-seg training set for this building (``engine.autolabel``).

Recordings: a session folder the service kept (``SEMMAP_RECORD``, ``app/recorder.py``: its bags in order), a ROS 2
bag (a rosbag2 directory, ``.mcap`` or ``.db3``: the bags ``semmap replay`` reads, with colour, depth, camera info
and TF to the map frame), or a directory written by ``semmap sim record`` (its ``meta.json``). The landmarks come
from the service's database (``SEMMAP_DATABASE_URL`` or ``--database-url``) or from a running service (``--url``).
"""

from __future__ import annotations

import argparse
import sys
import urllib.parse
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from app.cli.args import add_database_url, add_json
from app.cli.output import write_json


def bag_paths(path: Path) -> list[Path]:
    """The bags of a recording: ``path`` itself (a rosbag2 directory, .mcap or .db3), or the rosbag2 directories
    under it in name order (a recording the service kept: ``<robot>-session<id>/chunk-NNNNN``)."""
    if path.is_file() or (path / "metadata.yaml").is_file():
        return [path]
    return sorted(m.parent for m in path.rglob("metadata.yaml"))


def open_recording(path: Path, fixed_frame: str = "map") -> tuple[int, Iterator[Any]]:
    """(depth images in it, its :class:`~engine.autolabel.PosedFrame` s numbered across its bags): frames without
    colour or pose are left out (their numbers too)."""
    from engine.errors import InputError

    if not path.exists():
        raise InputError(f"{path}: no such recording")
    if (path / "meta.json").is_file():
        from engine.sim.sequence import posed_frames

        return posed_frames(path)
    import cv2

    from app.ros._bag import RosBag
    from engine.autolabel import PosedFrame

    paths = bag_paths(path)
    if not paths:
        raise InputError(f"{path}: neither a bag nor a folder of bags (a recording) nor a `semmap sim record` folder")
    bags = [RosBag(p, fixed_frame=fixed_frame) for p in paths]
    for p, bag in zip(paths, bags, strict=True):
        if not bag.plan.color:
            raise InputError(f"{p}: the bag has no colour images; labels need them")

    def frames() -> Iterator[PosedFrame]:
        k = -1  # every depth image counts, used or not: the val split is the recording's last part in time
        for bag in bags:
            with bag:
                for f in bag.frames():
                    k += 1
                    if f.T_map_camera is None or f.color is None:
                        continue
                    rgb = cv2.cvtColor(f.color, cv2.COLOR_BGR2RGB)
                    yield PosedFrame(k, f.stamp_ns, rgb, f.depth_m, f.T_map_camera, bag.intrinsics)

    return sum(b.n_depth for b in bags), frames()


def map_boxes(args: argparse.Namespace) -> list[Any]:
    """The map's landmarks to label with: verified ones (``--confirmed``: every confirmed one)."""
    from engine.autolabel import LabelBox
    from engine.errors import InputError
    from engine.footprint import Footprint

    if args.url:
        from app.client import ClientError, rest

        try:
            ref = urllib.parse.quote(args.map, safe="")
            rows = rest(args.url, "GET", f"/api/v1/maps/{ref}/landmarks", args.api_key)
        except ClientError as exc:
            raise InputError(f"{args.url}: {exc}") from exc
        items = [(r["id"], r["class_name"], r["footprint"], r["z_min"], r["z_max"], r["verified"]) for r in rows]
    else:
        from app.cli.database import sessions
        from app.db import store

        with sessions(args)() as db:
            m = store.map_by_ref(db, args.map)
            if m is None:
                raise InputError(f"no map {args.map!r} in this database (--database-url, SEMMAP_DATABASE_URL)")
            items = [
                (r.id, r.class_name, {"cx": r.cx, "cy": r.cy, "length": r.length, "width": r.width, "yaw": r.yaw},
                 r.z_min, r.z_max, r.verified)
                for r in store.find_landmarks(db, m.id)
            ]  # fmt: skip
    boxes = [LabelBox(i, c, Footprint(**fp), z0, z1) for i, c, fp, z0, z1, ok in items if ok or args.confirmed]
    if not boxes:
        hint = "" if args.confirmed else " (none is verified: verify them in the dashboard, or pass --confirmed)"
        raise InputError(f"map {args.map!r} has no landmarks to label with{hint}")
    return boxes


def cmd_autolabel(args: argparse.Namespace) -> int:
    from app.progress import Progress
    from engine.autolabel import LabelConfig, write_dataset
    from engine.errors import InputError

    try:
        boxes = map_boxes(args)
        n, frames = open_recording(Path(args.recording), args.fixed_frame)
        progress = Progress("autolabel", n, enabled=sys.stderr.isatty())
        config = LabelConfig(margin_m=args.margin, min_pixels=args.min_pixels)
        manifest = write_dataset(frames, n, boxes, args.out, args.every, args.val_fraction, config, progress)
        progress.close()
    except InputError as exc:
        print(f"semmap: error: {exc}", file=sys.stderr)
        return 2
    images, inst = manifest["images"], manifest["instances"]
    print(
        f"{len(boxes)} landmarks, {images['train']} train + {images['val']} val images, "
        f"{sum(inst.values())} instances ({', '.join(f'{c} {k}' for c, k in inst.items() if k)}) in {args.out}"
    )
    skipped = manifest["skipped"]
    if skipped:
        print("not labelled: " + ", ".join(f"{k} {v}" for k, v in sorted(skipped.items())))
    print(f"look them over: {Path(args.out) / 'contact_sheet.jpg'}")  # fmt: skip
    write_json(args.json, {k: v for k, v in manifest.items() if k != "frames"})
    return 0


def register(actions: Any) -> None:
    p = actions.add_parser(
        "autolabel",
        help="a map's verified landmarks projected into a recording: a YOLO-seg dataset for this building",
        description="For every --every-th frame of --recording, each verified landmark of --map (with --confirmed, "
        "every confirmed one) is rendered into the image as its 3D box at the frame's pose and cut by the depth "
        "image: the pixels whose surface lies in the box are the instance's mask. Instances mostly hidden, "
        "out of the image or tiny are skipped. Writes --out/data.yaml, images/, labels/ (train; the last "
        "--val-fraction of the recording, another part of the route, is val), manifest.json (per frame: "
        "landmark, visibility, truncation, fill) and contact_sheet.jpg to look the labels over.",
    )
    p.add_argument("--map", required=True, metavar="NAME", help="the map whose landmarks label the frames")
    p.add_argument("--recording", required=True, metavar="PATH",
                   help="a session folder the service recorded (SEMMAP_RECORD), a ROS 2 bag (directory, .mcap, "
                   ".db3) or a `semmap sim record` directory")  # fmt: skip
    p.add_argument("--out", required=True, metavar="DIR", help="the dataset folder to write (must not hold one)")
    p.add_argument("--every", type=int, default=5, metavar="K", help="label every K-th frame (default 5)")
    p.add_argument("--val-fraction", type=float, default=0.2, help="the recording's last part kept for val (0.2)")
    p.add_argument("--confirmed", action="store_true", help="label with every confirmed landmark, not only verified")
    p.add_argument("--margin", type=float, default=0.12, metavar="M",
                   help="depth tolerance in front of a box, metres (default 0.12; grows with range)")  # fmt: skip
    p.add_argument("--min-pixels", type=int, default=150, help="smallest mask kept, pixels (default 150)")
    p.add_argument("--fixed-frame", default="map", help="a bag's map frame in TF (default map)")
    p.add_argument("--url", default=None, help="read the map from this service instead of the database")
    p.add_argument("--api-key", default=None, help="the service's key (with --url)")
    add_database_url(p)
    add_json(p, "the manifest's summary")
    p.set_defaults(func=cmd_autolabel)
