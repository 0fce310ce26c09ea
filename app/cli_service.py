"""``semmap serve``, ``semmap demo``, ``semmap robot sim``, ``semmap keys``, ``semmap bench ingest``."""

from __future__ import annotations

import argparse
import asyncio
import logging
import math
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from typing import Any

log = logging.getLogger("semmap")


def _settings(args: argparse.Namespace) -> Any:
    from app.settings import Settings

    overrides = {
        k: v
        for k, v in {
            "host": getattr(args, "host", None),
            "port": getattr(args, "port", None),
            "database_url": getattr(args, "database_url", None),
            "detector": getattr(args, "detector", None),
            "allow_dev_mode": getattr(args, "allow_dev_mode", None) or None,
        }.items()
        if v is not None
    }
    return Settings(**overrides)


def _logging(level: str = "info") -> None:
    logging.basicConfig(level=level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")


class RedactKeys(logging.Filter):
    """Masks API keys sent as ``?api_key=`` (the dashboard's websockets) in uvicorn's access log lines."""

    PATTERN = re.compile(r"(?i)((?:api_key|token)=)[^&\s]+")

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.args, tuple):
            record.args = tuple(self.PATTERN.sub(r"\1***", a) if isinstance(a, str) else a for a in record.args)
        if isinstance(record.msg, str):
            record.msg = self.PATTERN.sub(r"\1***", record.msg)
        return True


def _port_in_use(host: str, port: int) -> bool:
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return True
    return False


def check_ports(settings: Any) -> None:
    """Refuse to start (before migrating anything) when the service's or the 3D view's port is taken."""

    wanted = [(settings.host, settings.port, "--port / SEMMAP_PORT")]
    if settings.viewer:  # where Service.start_viewer binds it
        wanted.append((settings.viewer_bind_host(), settings.viewer_port, "SEMMAP_VIEWER_PORT, or SEMMAP_VIEWER=0"))
    for host, port, how in wanted:
        if port and _port_in_use(host, port):
            raise SystemExit(
                f"semmap: error: {host}:{port} is already in use (another semmap serve?); choose another with {how}"
            )


def build_server(settings: Any) -> Any:
    """A uvicorn server for the app, with the ports, access rules and database checked (and migrated) first."""
    import uvicorn

    from app.auth import is_loopback
    from app.db.core import DatabaseError
    from app.main import create_app
    from app.service import Service
    from engine.errors import SemmapError

    check_ports(settings)
    try:
        service = Service(settings)
    except (DatabaseError, SemmapError) as exc:
        raise SystemExit(f"semmap: error: {exc}") from exc
    if service.keys.count() == 0 and not is_loopback(settings.host):
        service.close()
        raise SystemExit(
            f"semmap: error: refusing to serve on {settings.host} without API keys; create one with "
            "`semmap keys create --role admin --name NAME` (same database), or bind to 127.0.0.1"
        )
    app = create_app(settings, service)
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        ws_max_size=int(settings.max_message_mb * 1024 * 1024),
        ws_per_message_deflate=False,
        timeout_graceful_shutdown=10,
    )
    access = logging.getLogger("uvicorn.access")  # configured by uvicorn.Config above
    if not any(isinstance(f, RedactKeys) for f in access.filters):
        access.addFilter(RedactKeys())
    return uvicorn.Server(config)


def cmd_serve(args: argparse.Namespace) -> int:
    settings = _settings(args)
    _logging(settings.log_level)
    server = build_server(settings)
    server.run()
    return 0


def cmd_keys_create(args: argparse.Namespace) -> int:
    from app.auth import create_key
    from app.db.core import make_engine, prepare, session_factory
    from app.db.models import MapRow

    settings = _settings(args)
    engine = make_engine(settings.database_url)
    prepare(engine)
    with session_factory(engine).begin() as db:
        try:
            if args.map_id is not None and db.get(MapRow, args.map_id) is None:
                raise ValueError(f"--map-id {args.map_id}: no such map in this database")
            row, key = create_key(db, args.name, args.role, args.robot, args.map_id, args.any_map)
        except ValueError as exc:
            print(f"semmap: error: {exc}", file=sys.stderr)
            return 2
        print(f"created {row.role} key {row.id} {row.name!r}; the key (shown only now):")
        print(key)
    return 0


def cmd_keys_list(args: argparse.Namespace) -> int:
    from sqlalchemy import select

    from app.db.core import make_engine, prepare, session_factory
    from app.db.models import ApiKeyRow

    engine = make_engine(_settings(args).database_url)
    prepare(engine)
    with session_factory(engine)() as db:
        rows = list(db.scalars(select(ApiKeyRow).order_by(ApiKeyRow.id)))
        if not rows:
            where = engine.url.render_as_string(hide_password=True)
            print(f"no API keys in {where}: the service runs without authentication on loopback; "
                  "create one with `semmap keys create --role admin --name NAME`")  # fmt: skip
        for r in rows:
            state = f"revoked {r.revoked_at:%Y-%m-%d}" if r.revoked_at else "active"
            print(f"{r.id:4d}  {r.role:8s}  {r.name:24s}  robot={r.robot_id or '-':10s} map={r.map_id or '-'}  {state}")
    return 0


# ------------------------------------------------------------------ robot sim
async def _drive(args: argparse.Namespace, src: Any, quiet: bool) -> dict[str, Any]:
    from app.client import RobotClient, stream_frames
    from app.progress import Progress
    from app.simrobot import ensure_map, frame_messages

    api_key = args.api_key or os.environ.get("SEMMAP_API_KEY")
    info = ensure_map(args.url, src, api_key, args.map)
    hello = src.hello(info["name"])
    progress = Progress(f"robot {args.robot_id} -> {info['name']}", src.n_frames, enabled=not quiet)
    rate = None if args.rate == "max" else float(args.rate)
    t0 = time.perf_counter()
    async with RobotClient(args.url, args.robot_id, hello, api_key) as client:
        if client.welcome.get("resumed"):
            print(f"resuming session {client.welcome['session_id']} after frame {client.last_seq}")
        stats = await stream_frames(
            client,
            frame_messages(src, depth_format=args.depth_format),
            rate_hz=rate,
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


# ------------------------------------------------------------------ demo
def cmd_demo(args: argparse.Namespace) -> int:
    settings = _settings(args)
    settings.log_level = "warning"
    _logging("warning")
    server = build_server(settings)
    thread = threading.Thread(target=server.run, name="uvicorn", daemon=True)
    thread.start()
    while not server.started:
        if not thread.is_alive():
            print("semmap: error: the server did not start (see the log above)", file=sys.stderr)
            return 2
        time.sleep(0.05)
    base = f"http://{settings.host}:{settings.port}"
    print(f"semmap demo: service on {base} (database {settings.database_url})")
    from app.main import FRONTEND

    if (FRONTEND / "index.html").exists():
        print(f"  dashboard:   {base}/")
    print(f"  API docs:    {base}/docs")
    print(f"  landmarks:   {base}/api/v1/maps/sim-building-{args.seed}/landmarks")
    cmd = [
        sys.executable, "-m", "app.cli", "robot", "sim",
        "--url", f"ws://{settings.host}:{settings.port}",
        "--seed", str(args.seed), "--rate", str(args.rate), "--robot-id", "demo-robot",
    ]  # fmt: skip
    if args.frames:
        cmd += ["--frames", str(args.frames)]
    robot = subprocess.Popen(cmd)
    try:
        rc = robot.wait()
        if rc != 0:
            print(f"semmap demo: the simulated robot exited with {rc}", file=sys.stderr)
        if args.once:
            return rc
        print("semmap demo: patrol finished; the service keeps serving the map (Ctrl-C to stop)")
        while thread.is_alive():
            time.sleep(0.5)
    except KeyboardInterrupt:
        robot.send_signal(signal.SIGINT)
    finally:
        server.should_exit = True
        thread.join(15)
    return 0


# ------------------------------------------------------------------ map import and queries
def _db(args: argparse.Namespace) -> Any:
    from app.db.core import make_engine, prepare, session_factory

    engine = make_engine(_settings(args).database_url)
    prepare(engine)
    return session_factory(engine)


def cmd_map_import(args: argparse.Namespace) -> int:
    from app.query import import_map_files

    sessions = _db(args)
    with sessions.begin() as db:
        row, added = import_map_files(db, args.yaml, args.name, args.landmarks, args.description)
        print(
            f"map {row.name!r} (id {row.id}): {row.width}x{row.height} cells @ {row.resolution} m"
            + (f", {added} landmarks imported from {args.landmarks}" if args.landmarks else "")
        )
    return 0


def _xy(text: str) -> tuple[float, float]:
    try:
        x, y = (float(v) for v in text.split(","))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected X,Y in map metres, got {text!r}") from exc
    return x, y


def cmd_query(args: argparse.Namespace) -> int:
    import json

    from sqlalchemy import select

    from app.db.models import MapRow
    from app.query import MapQueries

    sessions = _db(args)
    with sessions() as db:
        row = db.scalars(select(MapRow).where(MapRow.name == args.map)).first()
        if row is None:
            names = list(db.scalars(select(MapRow.name).order_by(MapRow.name)))
            where = sessions.kw["bind"].url.render_as_string(hide_password=True)
            print(f"semmap: error: no map {args.map!r} in {where}; maps there: {', '.join(names) or '(none)'} "
                  "(another database? --database-url / SEMMAP_DATABASE_URL)", file=sys.stderr)  # fmt: skip
            return 2
        out = MapQueries().answer(db, row, args.text, args.at, None, None, args.count)
    if args.json:
        print(json.dumps(out, indent=2, default=str))
        return 0
    parse = out["parse"]
    print(f"understood: {json.dumps(parse)}")
    print(out.get("message", ""))
    for r in out.get("results", [])[: args.count or 5]:
        lm = r["landmark"]
        fp = lm["footprint"]
        line = f"  #{lm['id']} {lm['class']} at ({fp['cx']:.2f}, {fp['cy']:.2f})"
        if r.get("travel_m") is not None:
            line += f": {r['travel_m']:.2f} m by route ({r['straight_line_m']:.2f} m straight)"
        elif r.get("reachable") is False:
            line += f": unreachable ({r.get('reason', '')})"
        if r.get("goal"):
            p, q = r["goal"]["pose"]["position"], r["goal"]["pose"]["orientation"]
            line += f"; goal ({p['x']:.2f}, {p['y']:.2f}) yaw {math.degrees(2 * math.atan2(q['z'], q['w'])):.0f} deg"
        print(line)
    for u in out.get("unreachable", []):
        print(f"  #{u['id']} {u['class']}: unreachable ({u.get('reason', '')})")
    return 0


def cmd_bench_query(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from engine.query.bench import bench_query

    result = bench_query(size=args.size, n_landmarks=args.landmarks, queries=args.queries, seed=args.seed)
    if args.json:
        p = Path(args.json)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {p}")
    return 0


def _resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, got {text!r}") from exc
    return w, h


def _rate(text: str) -> str:
    if text == "max":
        return text
    try:
        if float(text) > 0:
            return text
    except ValueError:
        pass
    raise argparse.ArgumentTypeError(f"rate must be frames per second > 0 or 'max', got {text!r}")


def _server_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--host", default=None, help="bind address (default 127.0.0.1; SEMMAP_HOST)")
    p.add_argument("--port", type=int, default=None, help="port (default 8000; SEMMAP_PORT)")
    p.add_argument(
        "--database-url", default=None,
        help="SQLAlchemy URL (default: semmap.db in the user's data directory; SEMMAP_DATABASE_URL)"
    )


def add_service_commands(sub: Any) -> None:
    """Register the service commands on the top-level subparsers."""
    sv = sub.add_parser(
        "serve",
        help="run the service (REST, robot websocket, metrics) on the configured database",
        description="Run semmap's service. Settings come from SEMMAP_* environment variables (see app/settings.py); "
        "the flags override them. On 127.0.0.1 with no API keys it runs in local development mode; once keys "
        "have existed, revoking the last one does not bring that mode back (see --allow-dev-mode).",
    )
    _server_args(sv)
    sv.add_argument(
        "--detector", default=None, help="'edge' (robots send detections), 'model' (shipped MS-YOLO) or an .onnx"
    )
    sv.add_argument(
        "--allow-dev-mode",
        action="store_true",
        help="on 127.0.0.1, run in local development mode when every API key has been revoked "
        "(SEMMAP_ALLOW_DEV_MODE; without it such a service refuses every request until `semmap keys create`)",
    )
    sv.set_defaults(func=cmd_serve)

    dm = sub.add_parser(
        "demo",
        help="the service plus a simulated robot patrolling a generated building (oracle detector)",
        description="Start the service, stream one simulated patrol to it (detections from the simulator's oracle, "
        "clearly not a model), and keep serving the map until Ctrl-C. A later `semmap serve` reopens the database.",
    )
    _server_args(dm)
    dm.add_argument("--seed", type=int, default=1, help="building seed (default 1)")
    dm.add_argument("--rate", type=_rate, default="10", help="frames per second the robot sends, or 'max' (default 10)")
    dm.add_argument("--frames", type=int, default=None, help="stop the patrol after this many frames")
    dm.add_argument("--once", action="store_true", help="exit when the patrol is done")
    dm.set_defaults(func=cmd_demo)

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
    rs.add_argument("--rate", type=_rate, default="10", help="frames per second, or 'max' (default 10, the sim's rate)")
    rs.add_argument("--window", type=int, default=4, help="unacknowledged frames allowed (0: do not wait; default 4)")
    rs.add_argument("--frames", type=int, default=None, help="at most this many frames")
    rs.add_argument("--noise", default="default", help="none, default or harsh")
    rs.add_argument(
        "--resolution", type=_resolution, default=(640, 480), metavar="WxH", help="image size (default 640x480)"
    )
    rs.add_argument(
        "--depth-format", default="raw+zstd", choices=["raw+zstd", "raw+lz4", "raw", "png16"],
        help="depth encoding on the wire (default raw+zstd: 5x cheaper to decode than png16, 20%% larger)",
    )  # fmt: skip
    rs.add_argument("--api-key", default=None, metavar="KEY", help="API key (default: SEMMAP_API_KEY)")
    rs.add_argument("--quiet", action="store_true", help="no progress bar")
    rs.set_defaults(func=cmd_robot_sim)

    qy = sub.add_parser(
        "query",
        help='plain-words query on a stored map: "nearest fire extinguisher" -> landmark, route, Nav2 goal',
        description="Answer a question about a map in the database named by SEMMAP_DATABASE_URL (the service's): "
        "the structured parse, the landmark(s), travel distance on the occupancy grid and straight-line distance, "
        "and a goal pose (PoseStamped-shaped in --json).",
    )
    qy.add_argument("text", help='e.g. "nearest fire extinguisher", "how many doors", "where is the evacuation box"')
    qy.add_argument("--map", required=True, help="map name")
    qy.add_argument("--at", type=_xy, default=None, metavar="X,Y", help="start, map metres")
    qy.add_argument("--count", type=int, default=None, help="how many results")
    qy.add_argument("--json", action="store_true", help="print the whole answer as JSON")
    qy.add_argument("--database-url", default=None)
    qy.set_defaults(func=cmd_query)

    ks = sub.add_parser("keys", help="API keys (written straight to the database named by SEMMAP_DATABASE_URL)")
    ks_sub = ks.add_subparsers(dest="keys_command", required=True, metavar="ACTION")
    kc = ks_sub.add_parser("create", help="create a key and print it (once)")
    kc.add_argument("--name", required=True)
    kc.add_argument("--role", required=True, choices=["robot", "operator", "admin"])
    kc.add_argument("--robot", default=None, help="robot keys: the robot id it may stream as")
    kc.add_argument(
        "--map-id", type=int, default=None, metavar="N",
        help="limit the key to map N (a robot key streams to this map; it needs --map-id or --any-map)",
    )  # fmt: skip
    kc.add_argument("--any-map", action="store_true", help="a robot key without --map-id: may stream to every map")
    kc.add_argument("--database-url", default=None)
    kc.set_defaults(func=cmd_keys_create)
    kl = ks_sub.add_parser("list", help="list keys (never the keys themselves)")
    kl.add_argument("--database-url", default=None)
    kl.set_defaults(func=cmd_keys_list)
