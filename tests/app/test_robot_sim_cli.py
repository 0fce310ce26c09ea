"""``semmap robot sim`` as a user runs it against a real server: the addresses it takes, the ones it refuses."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

from tests.app.conftest import free_port


def semmap(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "app.cli", *args], capture_output=True, text=True, timeout=300)


SMALL = ("--frames", "3", "--resolution", "160x120", "--rate", "max", "--quiet")


def test_robot_sim_takes_an_http_url(server_factory: Any, tmp_path: Path) -> None:
    server = server_factory(f"sqlite:///{tmp_path / 'semmap.db'}").start()
    out = semmap("robot", "sim", "--url", server.http, *SMALL)
    assert out.returncode == 0, out.stderr
    assert "patrol done: 3 frames sent, 3 accepted" in out.stdout
    assert "Traceback" not in out.stderr


def test_robot_sim_refuses_a_bad_url_in_one_line() -> None:
    port = free_port()  # nothing listens there
    for url in (
        "ftp://127.0.0.1:8000",
        "127.0.0.1:8000",
        "http://",
        f"ws://127.0.0.1:{port}",
        "http://no-such-host.invalid:80",
    ):
        out = semmap("robot", "sim", "--url", url, *SMALL)
        assert out.returncode == 2, (url, out.stdout, out.stderr)
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("semmap: error: "), (url, out.stderr)


def test_robot_sim_help_names_both_url_forms() -> None:
    out = semmap("robot", "sim", "--help")
    assert out.returncode == 0
    assert "http://HOST:PORT" in out.stdout and "ws://HOST:PORT" in out.stdout
