"""``semmap serve`` and ``semmap demo``: the service under uvicorn, alone or with one simulated patrol."""

from __future__ import annotations

import argparse
import logging
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from typing import Any

from app.cli import args as types
from app.cli.args import add_server
from app.cli.database import settings_from

log = logging.getLogger("semmap")


def setup_logging(level: str = "info") -> None:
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

    from app.db.core import DatabaseError
    from app.main import StartupError, create_app, refuse_unprotected
    from app.service import Service
    from engine.errors import SemmapError

    check_ports(settings)
    try:
        service = Service(settings)
    except (DatabaseError, SemmapError) as exc:
        raise SystemExit(f"semmap: error: {exc}") from exc
    try:
        refuse_unprotected(service, settings)  # the app's start-up check, before uvicorn is started
    except StartupError as exc:
        raise SystemExit(f"semmap: error: {exc}") from exc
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
    settings = settings_from(args)
    setup_logging(settings.log_level)
    server = build_server(settings)
    server.run()
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    settings = settings_from(args)
    settings.log_level = "warning"
    setup_logging("warning")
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
        "--seed", str(args.seed), "--rate", types.rate_text(args.rate), "--robot-id", "demo-robot",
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


def register(sub: Any) -> None:
    sv = sub.add_parser(
        "serve",
        help="run the service (REST, robot websocket, metrics) on the configured database",
        description="Run semmap's service. Settings come from SEMMAP_* environment variables (see app/settings.py); "
        "the flags override them. On 127.0.0.1 with no API keys it runs in local development mode; once keys "
        "have existed, revoking the last one does not bring that mode back (see --allow-dev-mode).",
    )
    add_server(sv)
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
    add_server(dm)
    dm.add_argument("--seed", type=int, default=1, help="building seed (default 1)")
    dm.add_argument(
        "--rate", type=types.rate, default=10.0, help="frames per second the robot sends, or 'max' (default 10)"
    )
    dm.add_argument("--frames", type=int, default=None, help="stop the patrol after this many frames")
    dm.add_argument("--once", action="store_true", help="exit when the patrol is done")
    dm.set_defaults(func=cmd_demo)
