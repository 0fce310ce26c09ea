"""``semmap replay BAG``, ``semmap ros2 bridge|dds-bridge`` and ``semmap export ros``: ROS 2 bags, the live bridge,
ROS-native exports (``app.ros``). Bags are read with rosbags and the DDS bridge runs on cyclonedds (the ``ros``
extra); only the rclpy bridge needs ROS 2 itself."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from app.cli import args as types
from app.cli.args import add_json
from app.cli.output import write_json

_EPILOG_TOPICS = (
    "Topics are found from the message types and camera naming (/camera/color/image_raw, "
    "/camera/aligned_depth_to_color/image_raw, .../compressed, .../compressedDepth, */camera_info, /tf, "
    "/tf_static); the --*-topic options override that. Edge detections (what a robot running the detector "
    "itself publishes) are read from a std_msgs/String topic, default /semmap/detections, holding JSON "
    '{"stamp_ns": image stamp, "detections": [...]} with each detection as in a protocol frame '
    "(class, score, box, rle or polygons)."
)


def _topic_args(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("topics and frames")
    g.add_argument("--depth-topic", default=None, help="sensor_msgs/Image (16UC1, 32FC1) or .../compressedDepth")
    g.add_argument("--color-topic", default=None, help="sensor_msgs/Image (rgb8, bgr8, mono8) or CompressedImage")
    g.add_argument("--camera-info-topic", default=None, help="sensor_msgs/CameraInfo of the depth images' geometry")
    g.add_argument("--detections-topic", default=None, help="edge detections (std_msgs/String JSON)")
    g.add_argument("--no-color", action="store_true", help="ignore colour images")
    g.add_argument("--fixed-frame", default="map", help="the map frame TF must connect to the camera (default map)")
    g.add_argument("--camera-frame", default=None, help="the depth images' optical frame (default: CameraInfo's)")
    g.add_argument("--slop", type=float, default=0.02, metavar="S", help="colour/depth/detections pairing, seconds")
    g.add_argument(
        "--tf-wait", type=float, default=0.5, metavar="S", help="how far TF must run past an image before it is posed"
    )


def _open_bag(args: argparse.Namespace) -> Any:
    from app.ros import RosBag

    return RosBag(
        args.bag,
        depth_topic=args.depth_topic,
        color_topic=args.color_topic,
        camera_info_topic=args.camera_info_topic,
        detections_topic=args.detections_topic,
        no_color=args.no_color,
        fixed_frame=args.fixed_frame,
        camera_frame=args.camera_frame,
        slop_s=args.slop,
        wait_s=args.tf_wait,
    )


def _require_rosbags() -> None:
    from engine.errors import InputError

    try:
        import rosbags  # noqa: F401
    except ImportError:
        raise InputError("reading ROS 2 bags needs the rosbags package: pip install 'semmap[ros]'") from None


# --------------------------------------------------------------------------- replay
def cmd_replay(args: argparse.Namespace) -> int:
    _require_rosbags()
    from app.progress import Progress
    from app.ros import replay_offline, replay_online, write_offline
    from engine.errors import InputError

    if args.offline == bool(args.url):
        raise InputError("replay needs exactly one of --url ws://HOST:PORT (online) or --offline --out DIR")
    if args.offline and not args.out:
        raise InputError("--offline needs --out DIR for landmarks.json and the map files")
    if args.up != "z" and not args.offline:
        raise InputError(f"--up {args.up} works offline; online, the server maps in --fixed-frame, which must be z-up")
    bag = _open_bag(args)
    with bag:
        map_name = args.map or Path(args.bag).stem
        print(
            f"{bag.path}: {bag.n_depth} depth images over {bag.duration_s:.1f} s, camera {bag.camera_frame!r} "
            f"{bag.intrinsics.width}x{bag.intrinsics.height}, fixed frame {bag.fixed_frame!r}\n  {bag.plan.describe()}"
        )
        progress = Progress("replay", bag.n_depth, enabled=not args.quiet)
        if args.offline:
            detector = None
            config = None
            if args.detector:
                from app.detector import load
                from engine.registration.config import per_class_confirm

                detector = load(args.detector)
                config = per_class_confirm(detector.class_confirm)  # the rules tuned with it, as the service
            from app.settings import Settings

            weak = Settings().detector_weak_conf  # SEMMAP_DETECTOR_WEAK_CONF, as the service
            result = replay_offline(
                bag, detector, progress, occupancy=not args.no_occupancy, config=config, weak_conf=weak, up=args.up
            )
            summary = result.summary
            paths = write_offline(result, args.out, map_name, bag)
        else:
            from app.client import ClientError

            try:
                summary, _ = replay_online(
                    bag, args.url, map_name, args.robot_id, args.api_key, args.rate, args.window, progress,
                    color_format=args.color_format, occupancy=not args.no_occupancy,
                )
            except ClientError as exc:
                raise InputError(f"service at {args.url}: {exc}") from exc
            paths = []
        progress(bag.n_depth)
    for line in summary.lines():
        print(line)
    for p in paths:
        print(f"wrote {p}")
    write_json(args.json, {"map": map_name, **summary.as_dict()})
    return 0


# --------------------------------------------------------------------------- export
def cmd_export_ros(args: argparse.Namespace) -> int:
    _require_rosbags()
    from app.ros import load_records, write_exports
    from engine.errors import InputError

    if bool(args.landmarks) == bool(args.url):
        raise InputError("export ros needs exactly one of --landmarks landmarks.json or --url URL --map NAME")
    out = Path(args.out)
    map_files: list[tuple[str, bytes]] = []
    if args.landmarks:
        records = load_records(args.landmarks)
        beside = Path(args.landmarks).with_name("map.yaml")
        if beside.exists():
            map_files = _map_files(beside)
    else:
        if not args.map:
            raise InputError("--url needs --map NAME")
        from app.client import ClientError, rest

        try:
            records = rest(args.url, "GET", f"/api/v1/maps/{args.map}/landmarks", args.api_key)
            info = rest(args.url, "GET", f"/api/v1/maps/{args.map}", args.api_key)
            if info.get("has_grid"):
                y = rest(args.url, "GET", f"/api/v1/maps/{args.map}/export/map.yaml", args.api_key)
                pgm = rest(args.url, "GET", f"/api/v1/maps/{args.map}/export/map.pgm", args.api_key)
                map_files = [("map.yaml", _retarget(y)), ("map.pgm", pgm)]
        except ClientError as exc:
            raise InputError(f"service at {args.url}: {exc}") from exc
    paths = write_exports(records, out, args.frame_id, 0, args.storage)
    for name, data in map_files:
        (out / name).write_bytes(data)
        paths.append(out / name)
    print(f"{len(records)} landmarks exported")
    for p in paths:
        print(f"wrote {p}")
    return 0


def _retarget(y: Any) -> bytes:
    """The service's map.yaml with its image pointing at the map.pgm written beside it."""
    import yaml

    doc = yaml.safe_load(y if isinstance(y, bytes | str) else json.dumps(y))
    doc["image"] = "map.pgm"
    return yaml.safe_dump(doc, sort_keys=False).encode()


def _map_files(yaml_path: Path) -> list[tuple[str, bytes]]:
    from engine.occupancy import OccupancyMap

    grid = OccupancyMap.load(yaml_path)  # read as Nav2 reads it: a broken map fails here, not in Nav2
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        y = grid.save(Path(tmp) / "map")
        return [("map.yaml", y.read_bytes()), ("map.pgm", (Path(tmp) / "map.pgm").read_bytes())]


# --------------------------------------------------------------------------- bridge
def cmd_bridge(args: argparse.Namespace) -> int:
    try:
        import rclpy  # noqa: F401
    except ImportError:
        print(
            "semmap: error: the ROS 2 bridge needs rclpy, which comes with a ROS 2 installation (Humble or "
            "later), not from PyPI: source /opt/ros/<distro>/setup.bash in this shell, then install semmap "
            "into that Python (pip install 'semmap[ros]'). Bags replay without ROS: semmap replay BAG.",
            file=sys.stderr,
        )
        return 2
    from app.ros.bridge import run_bridge

    return run_bridge(args)


def cmd_dds_bridge(args: argparse.Namespace) -> int:
    try:
        import cyclonedds  # noqa: F401
    except ImportError:
        print(
            "semmap: error: the DDS bridge needs the cyclonedds package: pip install 'semmap[ros]'",
            file=sys.stderr,
        )
        return 2
    import os

    from app.client import ClientError
    from app.ros.dds import run_dds_bridge
    from engine.errors import InputError

    if args.domain is None:
        args.domain = int(os.environ.get("ROS_DOMAIN_ID", "0") or 0)
    try:
        summary = run_dds_bridge(args)
    except ClientError as exc:
        raise InputError(f"service at {args.url}: {exc}") from exc
    write_json(args.json, summary)
    return 0


# --------------------------------------------------------------------------- parsers
def register(sub: Any) -> None:
    rp = sub.add_parser(
        "replay",
        help="replay a ROS 2 bag (.db3 or MCAP) into a server or offline",
        description="Replay a ROS 2 bag (a rosbag2 directory, a .db3 or an .mcap file; read with rosbags, no ROS "
        "installation needed). Each depth image is a frame; colour and edge detections are paired to it by stamp "
        "within --slop; its pose is the TF chain from --fixed-frame to the camera's optical frame interpolated at "
        "the image stamp. --url streams the frames to a semmap service (the map is created when missing); "
        "--offline maps them in-process and writes landmarks.json (REST-shaped records and the summary), "
        "registrar_state.json and map.yaml/map.pgm (a log-odds grid from the depth) to --out. Offline detections "
        "come from the bag's edge-detections topic or --detector (model or MODEL.onnx); without either, offline "
        "replay writes the occupancy grid only. " + _EPILOG_TOPICS,
    )
    rp.add_argument("bag", help="rosbag2 directory, .db3 or .mcap")
    mode = rp.add_argument_group("mode")
    mode.add_argument("--url", default=None, help="stream to this service (ws://HOST:PORT)")
    mode.add_argument("--offline", action="store_true", help="map in-process instead")
    mode.add_argument("--out", default=None, metavar="DIR", help="offline: where to write the results")
    rp.add_argument("--map", default=None, metavar="NAME", help="map name (default: the bag's name)")
    rp.add_argument("--rate", type=types.rate, default=1.0, help="online: times the recorded frame rate, or 'max'")
    rp.add_argument("--window", type=int, default=8, help="online: unacknowledged frames in flight")
    rp.add_argument("--robot-id", default="bag-replay", help="online: the robot id to stream as")
    rp.add_argument("--api-key", default=None, help="online: a robot or admin key")
    rp.add_argument("--detector", default=None, metavar="model|MODEL.onnx",
                    help="offline: detect on the colour images (model: the shipped MS-YOLO)")
    rp.add_argument("--color-format", choices=("png", "jpeg"), default="png",
                    help="online: how raw colour images travel to the server's detector: png (lossless, the "
                    "pixels an offline replay sees; default) or jpeg (quality 85, smaller, other pixels); "
                    "compressed images travel as recorded")
    rp.add_argument("--up", choices=("z", "y", "-y"), default="z",
                    help="offline: the --fixed-frame's up axis (default z, as ROS maps; y or -y for a vision-style "
                    "world such as 7-Scenes'); a fixed frame that is not z-up is refused unless this says so")
    rp.add_argument("--no-occupancy", action="store_true",
                    help="skip the occupancy grid (offline: map.yaml/.pgm; online: the grid stored as the map's)")
    add_json(rp, "the summary")
    rp.add_argument("--quiet", action="store_true", help="no progress bar")
    _topic_args(rp)
    rp.set_defaults(func=cmd_replay)

    ros2 = sub.add_parser("ros2", help="run on a ROS 2 robot: the live bridge (rclpy or DDS)")
    ros2_sub = ros2.add_subparsers(dest="ros2_command", required=True, metavar="ACTION")
    br = ros2_sub.add_parser(
        "bridge",
        help="subscribe to the camera and TF, stream to the service, republish landmarks",
        description="A ROS 2 node (needs rclpy from a ROS 2 installation): subscribes to the depth, colour, "
        "camera_info, /tf, /tf_static and edge-detections topics with sensor-data QoS, streams frames to the "
        "service with the client library, republishes the map's landmarks as visualization_msgs/MarkerArray "
        "(/semmap/landmarks/markers) and vision_msgs/Detection3DArray (/semmap/landmarks/detections) every "
        "--publish-period seconds, and with --goal-query sends the answer's goal to Nav2's NavigateToPose. "
        "Topics default to /camera/aligned_depth_to_color/image_raw, /camera/color/image_raw, "
        "/camera/color/camera_info.",
    )
    br.add_argument("--url", required=True, help="the service (ws://HOST:PORT)")
    br.add_argument("--map", required=True, metavar="NAME", help="map name (created when missing)")
    br.add_argument("--robot-id", default="ros2-bridge")
    br.add_argument("--api-key", default=None)
    br.add_argument("--depth-topic", default="/camera/aligned_depth_to_color/image_raw")
    br.add_argument("--depth-compressed", action="store_true", help="the depth topic is a compressedDepth transport")
    br.add_argument("--color-topic", default="/camera/color/image_raw")
    br.add_argument("--color-compressed", action="store_true", help="the colour topic is a CompressedImage")
    br.add_argument("--no-color", action="store_true")
    br.add_argument("--camera-info-topic", default="/camera/color/camera_info")
    br.add_argument("--detections-topic", default=None, help="edge detections (std_msgs/String JSON)")
    br.add_argument("--fixed-frame", default="map")
    br.add_argument("--slop", type=float, default=0.02, metavar="S")
    br.add_argument("--publish-period", type=float, default=2.0, metavar="S")
    br.add_argument("--goal-query", default=None, help='e.g. "nearest fire extinguisher": send its goal to Nav2')
    br.add_argument("--nav2-action", default="navigate_to_pose")
    br.set_defaults(func=cmd_bridge)

    db = ros2_sub.add_parser(
        "dds-bridge",
        help="the bridge on DDS itself (Cyclone DDS from PyPI): no ROS installation needed",
        description="The live bridge as a plain DDS participant (the cyclonedds package, no ROS installation): "
        "subscribes to the ROS 2 topics (rt/... names, ROS 2's DDS type names, CDR) of the depth and colour "
        "images and both camera_infos with sensor-data QoS, /tf reliable and /tf_static transient-local, and the "
        "edge detections; streams frames to the service as `ros2 bridge` does; republishes the map's landmarks "
        "as visualization_msgs/MarkerArray (/semmap/landmarks/markers) and vision_msgs/Detection3DArray "
        "(/semmap/landmarks/detections), and with --goal-query the answer's goal as geometry_msgs/PoseStamped on "
        "--goal-topic. Runs until Ctrl-C, then sends the frames still waiting for TF and prints a summary. "
        "Cyclone DDS reads CYCLONEDDS_URI; the domain is --domain or ROS_DOMAIN_ID.",
    )
    db.add_argument("--url", required=True, help="the service (ws://HOST:PORT)")
    db.add_argument("--map", required=True, metavar="NAME", help="map name (created when missing)")
    db.add_argument("--robot-id", default="ros2-bridge")
    db.add_argument("--api-key", default=None)
    db.add_argument("--domain", type=int, default=None, help="DDS domain (default ROS_DOMAIN_ID, else 0)")
    db.add_argument("--loopback", action="store_true", help="this host only: loopback, no multicast")
    db.add_argument("--depth-topic", default="/camera/aligned_depth_to_color/image_raw")
    db.add_argument("--depth-compressed", action="store_true", help="the depth topic is a compressedDepth transport")
    db.add_argument("--color-topic", default="/camera/color/image_raw")
    db.add_argument("--color-compressed", action="store_true", help="the colour topic is a CompressedImage")
    db.add_argument("--no-color", action="store_true")
    db.add_argument("--camera-info-topic", default="/camera/color/camera_info")
    db.add_argument("--depth-camera-info-topic", default="/camera/aligned_depth_to_color/camera_info",
                    help="the depth's own camera_info (the first of the two to arrive is used)")
    db.add_argument("--detections-topic", default=None, help="edge detections (std_msgs/String JSON)")
    db.add_argument("--fixed-frame", default="map")
    db.add_argument("--slop", type=float, default=0.02, metavar="S")
    db.add_argument("--tf-wait", type=float, default=0.1, metavar="S",
                    help="how far TF must run past an image before it is posed")
    db.add_argument("--history", type=int, default=5, metavar="N",
                    help="images and camera infos each reader keeps until taken (sensor-data QoS: 5)")
    db.add_argument("--queue", type=int, default=4, metavar="N",
                    help="frames waiting for the link; the oldest is dropped when full")
    db.add_argument("--window", type=int, default=4, help="unacknowledged frames in flight")
    db.add_argument("--publish-period", type=float, default=2.0, metavar="S")
    db.add_argument("--goal-query", default=None, help='e.g. "nearest fire extinguisher": publish its goal')
    db.add_argument("--goal-topic", default="/semmap/goal", help="geometry_msgs/PoseStamped topic for the goal")
    db.add_argument("--status-period", type=float, default=1.0, metavar="S", help="status line at most this often")
    add_json(db, "the summary")
    db.set_defaults(func=cmd_dds_bridge)

    ex = sub.add_parser("export", help="export landmarks in other systems' formats")
    ex_sub = ex.add_subparsers(dest="export_command", required=True, metavar="FORMAT")
    er = ex_sub.add_parser(
        "ros",
        help="landmarks as ROS 2 messages (JSON/YAML dumps and a bag), the paper's YAML, map_server files",
        description="Write to --out: detections3d.json/.yaml (vision_msgs/Detection3DArray), markers.json/.yaml "
        "(visualization_msgs/MarkerArray: a CUBE and a TEXT per landmark), semantic_rectangles.yaml (the source "
        "paper's layout, readable by `semmap map import --landmarks`), landmarks_bag/ (a rosbag2 with the two "
        "arrays on /semmap/landmarks/markers and /semmap/landmarks/detections) and map.yaml/map.pgm when a map "
        "exists. From an offline replay (--landmarks DIR/landmarks.json; its map.yaml beside it) or a running "
        "service (--url URL --map NAME).",
    )
    er.add_argument("--landmarks", default=None, metavar="landmarks.json", help="an offline replay's landmarks")
    er.add_argument("--url", default=None, help="the service (http:// or ws://HOST:PORT)")
    er.add_argument("--map", default=None, metavar="NAME")
    er.add_argument("--api-key", default=None)
    er.add_argument("--out", required=True, metavar="DIR")
    er.add_argument("--frame-id", default="map")
    er.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap", help="the bag's storage format")
    er.set_defaults(func=cmd_export_ros)
