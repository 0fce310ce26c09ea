"""Real databases (a SQLite file and a fresh PostgreSQL database per test), real servers on loopback."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[2]
CHROMIUM = os.environ.get("SEMMAP_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
]  # fmt: skip


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    """Debian's Chromium, headless, for the tests that drive the dashboard or the 3D view."""
    if not Path(CHROMIUM).exists():
        pytest.fail(f"Chromium not found at {CHROMIUM}: `apt-get install chromium` (.ci/run does)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        yield b
        b.close()


PG_ADMIN_URL = os.environ.get("SEMMAP_TEST_POSTGRES", "postgresql+psycopg://postgres@127.0.0.1:5432/postgres")


def _pg_admin() -> object:
    from sqlalchemy import create_engine

    return create_engine(PG_ADMIN_URL, isolation_level="AUTOCOMMIT")


@pytest.fixture(scope="session")
def pg_available() -> bool:
    from sqlalchemy import text

    try:
        with _pg_admin().connect() as conn:  # type: ignore[attr-defined]
            conn.execute(text("SELECT 1"))
    except Exception as exc:
        if os.environ.get("SEMMAP_TEST_NO_POSTGRES") == "1":
            return False
        pytest.fail(
            f"PostgreSQL is not reachable at {PG_ADMIN_URL} ({exc.__class__.__name__}): start it "
            "(.ci/run does), or set SEMMAP_TEST_NO_POSTGRES=1 to skip the PostgreSQL half of the tests"
        )
    return True


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request: pytest.FixtureRequest, tmp_path: Path, pg_available: bool) -> Iterator[str]:
    """A fresh, empty database: a SQLite file, or a new PostgreSQL database dropped afterwards."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'semmap.db'}"
        return
    if not pg_available:
        pytest.skip("SEMMAP_TEST_NO_POSTGRES=1")
    yield from _pg_database()


@pytest.fixture
def pg_url(pg_available: bool) -> Iterator[str]:
    """A fresh PostgreSQL database, dropped afterwards (tests of several servers on one database)."""
    if not pg_available:
        pytest.skip("SEMMAP_TEST_NO_POSTGRES=1")
    yield from _pg_database()


def _pg_database() -> Iterator[str]:
    from sqlalchemy import text

    name = f"semmap_test_{uuid.uuid4().hex[:12]}"
    admin = _pg_admin()
    with admin.connect() as conn:  # type: ignore[attr-defined]
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    try:
        yield PG_ADMIN_URL.rsplit("/", 1)[0] + "/" + name
    finally:
        with admin.connect() as conn:  # type: ignore[attr-defined]
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()  # type: ignore[attr-defined]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Server:
    """``semmap serve`` in a subprocess on 127.0.0.1 (so a test can SIGKILL it and start it again)."""

    def __init__(self, db_url: str, log_path: Path, *args: str, **env: str) -> None:
        self.db_url = db_url
        self.args = args
        """Further ``semmap serve`` flags."""
        self.port = free_port()
        self.log_path = log_path
        self.env = {**os.environ, "SEMMAP_DATABASE_URL": db_url, "SEMMAP_VIEWER": "0", **env}
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def http(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def start(self, timeout: float = 60.0) -> Server:
        log = self.log_path.open("ab")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "app.cli", "serve", "--host", "127.0.0.1", "--port", str(self.port), *self.args],
            cwd=ROOT,
            env=self.env,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}:\n{self.log()}")
            try:
                with urllib.request.urlopen(self.http + "/api/v1/health", timeout=1) as r:
                    if r.status == 200:
                        return self
            except OSError:
                time.sleep(0.1)
        raise RuntimeError(f"server did not come up in {timeout} s:\n{self.log()}")

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")[-4000:] if self.log_path.exists() else ""

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.kill()


@pytest.fixture
def server_factory(tmp_path: Path) -> Iterator[object]:
    servers: list[Server] = []

    def make(db_url: str, *args: str, **env: str) -> Server:
        s = Server(db_url, tmp_path / f"server-{len(servers)}.log", *args, **env)
        servers.append(s)
        return s

    yield make
    for s in servers:
        s.stop()


@pytest.fixture(scope="session")
def sequence_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A recorded simulated patrol (building 1, 320x240, colour): the robot's side of the e2e tests."""
    from engine.sim.noise import noise_preset
    from engine.sim.robot import RobotConfig
    from engine.sim.run import make_run
    from engine.sim.sequence import record
    from engine.sim.world import generate_world

    out = tmp_path_factory.mktemp("seq") / "building-1"
    world = generate_world(1)
    run = make_run(world, RobotConfig(width=320, height=240), noise_preset("default"), 1)
    record(run, out, "default", max_frames=160)
    return out
