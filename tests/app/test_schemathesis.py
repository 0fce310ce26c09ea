"""The REST API against its own OpenAPI document: schemathesis (every check, stateful phase included) against a
real ``semmap serve`` on loopback, in local development mode and with keys enforced."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

pytestmark = pytest.mark.slow

# A schema cannot state every rule of this API (a body naming a map that does not exist, map files that are no
# map, a robot key without its robot), so requests that fit the schema may still be refused with a 4xx: the
# "schema-valid data is accepted" check is left out. Every other check runs.
COMMON = ["--checks", "all", "--exclude-checks", "positive_data_acceptance", "--max-examples", "15",
          "--workers", "1", "--seed", "7", "--no-color"]  # fmt: skip


def _schemathesis(url: str, *args: str) -> subprocess.CompletedProcess[str]:
    exe = shutil.which("schemathesis", path=str(Path(sys.executable).parent))
    assert exe, "schemathesis is a dev dependency (pip install -e '.[dev]')"
    return subprocess.run(
        [exe, "run", f"{url}/openapi.json", *COMMON, *args], capture_output=True, text=True, timeout=900
    )


def _verdict(out: subprocess.CompletedProcess[str]) -> str:
    return out.stdout[-6000:] + out.stderr[-2000:]


def test_development_mode_keeps_to_its_schema(server_factory: Any, tmp_path: Path) -> None:
    server = server_factory(f"sqlite:///{tmp_path / 'semmap.db'}").start()
    # Local development mode ignores keys by design, and creating a key would end it mid-run.
    out = _schemathesis(
        server.http, "--exclude-checks", "positive_data_acceptance,ignored_auth",
        "--exclude-operation-id", "add_key_api_v1_keys_post",
    )  # fmt: skip
    assert out.returncode == 0, _verdict(out)
    assert "Stateful" in out.stdout and " passed" in out.stdout


def test_with_keys_it_keeps_to_its_schema_and_refuses_bad_keys(server_factory: Any, tmp_path: Path) -> None:
    import os

    db = f"sqlite:///{tmp_path / 'semmap.db'}"
    created = subprocess.run(
        [sys.executable, "-m", "app.cli", "keys", "create", "--role", "admin", "--name", "st"],
        env={**os.environ, "SEMMAP_DATABASE_URL": db}, capture_output=True, text=True, check=True, timeout=300,
    )  # fmt: skip
    key = created.stdout.strip().splitlines()[-1]
    server = server_factory(db).start()
    # Revoking its own key would lock the run out: key deletion is covered by tests/app/test_auth.py.
    out = _schemathesis(
        server.http, "-H", f"Authorization: Bearer {key}",
        "--exclude-operation-id", "delete_key_api_v1_keys__key_id__delete",
    )  # fmt: skip
    assert out.returncode == 0, _verdict(out)
    assert "Stateful" in out.stdout and " passed" in out.stdout
