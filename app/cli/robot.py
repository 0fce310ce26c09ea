"""``semmap robot sim``: one simulated patrol streamed to a server with the client library, as a robot would."""

from __future__ import annotations

import argparse
import asyncio
import os
import sys
import time
from typing import Any

from app.cli import args as types


async def _drive(args: argparse.Namespace, src: Any, quiet: bool) -> dict[str, Any]:
    from app.client import RobotClient, stream_frames
    from app.progress import Progress
    from app.simrobot import ensure_map, frame_messages

    api_key = args.api_key or os.environ.get("SEMMAP_API_KEY")
    info = ensure_map(args.url, src, api_key, args.map)
    hello = src.hello(info["name"])
    progress = Progress(f"robot {args.robot_id} -> {info['name']}", src.n_frames, enabled=not quiet)
    t0 = time.perf_counter()
    async with RobotClient(args.url, args.robot_id, hello, api_key) as client:
        if client.welcome.get("resumed"):
            print(f"resuming session {client.welcome['session_id']} after frame {client.last_seq}")
        stats = await stream_frames(
            client,
            frame_messages(src, depth_format=args.depth_format),
            rate_hz=args.rate,
            window=args.window if args.window > 0 else None,
            resend=True,
            progress=lambda n: progress(n),
        )
    wall = time.perf_counter() - t0
    created = sum(1 for e in stats.events if e.get("kind") == "created")
    return {
        "map": info["name"],
        "frames_sent": stats.sent,
        "accepted": stats.accepted,
        "dropped": stats.dropped,
        "rejected": stats.rejected,
        "duplicate": stats.duplicate,
        "reconnects": stats.reconnects,
        "landmarks_created": created,
        "errors": len(stats.errors),
        "seconds": round(wall, 2),
    }


def cmd_robot_sim(args: argparse.Namespace) -> int:
    from app.client import ClientError, ws_url
    from app.simrobot import live_source, recorded_source

    try:
        args.url = ws_url(args.url)  # checked before the patrol is rendered
    except ClientError as exc:
        print(f"semmap: error: --url: {exc}", file=sys.stderr)
        return 2
    if args.sequence:
        src = recorded_source(args.sequence, args.frames)
    else:
        src = live_source(args.seed, args.noise, args.resolution, args.frames)
    try:
        summary = asyncio.run(_drive(args, src, args.quiet))
    except ClientError as exc:
        print(f"semmap: error: {exc}", file=sys.stderr)
        return 2
    print(
        f"patrol done: {summary['frames_sent']} frames sent, {summary['accepted']} accepted, "
        f"{summary['dropped']} dropped, {summary['rejected']} rejected, {summary['reconnects']} reconnects; "
        f"{summary['landmarks_created']} landmarks created on map {summary['map']!r} in {summary['seconds']} s"
    )
    return 0


def register(sub: Any) -> None:
    rb = sub.add_parser("robot", help="robot-side tools")
    rb_sub = rb.add_subparsers(dest="robot_command", required=True, metavar="ACTION")
    rs = rb_sub.add_parser(
        "sim",
        help="stream one simulated patrol to a server, then exit",
        description="Render a generated building's patrol (or read a recorded one) and stream it to a semmap server "
        "with the client library: depth (raw+zstd), JPEG colour, TF, and the simulator's oracle detections. The map is "
        "imported first if the server does not have it (needs an admin key, or local development mode).",
    )
    rs.add_argument(
        "--url", required=True, metavar="URL",
        help="the server: ws://HOST:PORT or http://HOST:PORT (wss:// or https:// behind TLS), e.g. http://127.0.0.1:8000",
    )  # fmt: skip
    rs.add_argument("--seed", type=int, default=1, help="building seed (default 1)")
    rs.add_argument("--sequence", metavar="DIR", help="stream a recorded sequence (semmap sim record) instead")
    rs.add_argument("--robot-id", default="sim-1", metavar="ID", help="robot id (default sim-1)")
    rs.add_argument("--map", default=None, help="map name (default sim-building-SEED)")
    rs.add_argument(
        "--rate", type=types.rate, default=10.0, help="frames per second, or 'max' (default 10, the sim's rate)"
    )
    rs.add_argument("--window", type=int, default=4, help="unacknowledged frames allowed (0: do not wait; default 4)")
    rs.add_argument("--frames", type=int, default=None, help="at most this many frames")
    rs.add_argument("--noise", default="default", help="none, default or harsh")
    rs.add_argument(
        "--resolution", type=types.resolution, default=(640, 480), metavar="WxH", help="image size (default 640x480)"
    )
    rs.add_argument(
        "--depth-format", default="raw+zstd", choices=["raw+zstd", "raw+lz4", "raw", "png16"],
        help="depth encoding on the wire (default raw+zstd: 5x cheaper to decode than png16, 20%% larger)",
    )  # fmt: skip
    rs.add_argument("--api-key", default=None, metavar="KEY", help="API key (default: SEMMAP_API_KEY)")
    rs.add_argument("--quiet", action="store_true", help="no progress bar")
    rs.set_defaults(func=cmd_robot_sim)
