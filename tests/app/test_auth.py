"""Authentication modes of a real server on loopback: local development mode only while no key ever
existed (or when the operator allows it), every change of mode in the log."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import websockets

from app.client import ClientError, rest
from app.protocol import unpack

pytestmark = pytest.mark.slow


def _wait_for(what: str, check: Callable[[], bool], timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not check():
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout:.0f} s: {what}")
        time.sleep(0.05)


def _refused(url: str, method: str, path: str, key: str | None = None, body: Any = None) -> str:
    with pytest.raises(ClientError) as info:
        rest(url, method, path, key, body=body)
    assert info.value.status == 401, info.value
    return str(info.value)


def _stream_close_code(ws_url: str) -> int | None:
    async def go() -> int | None:
        async with websockets.connect(f"{ws_url}/api/v1/robots/r1/stream") as ws:
            try:
                while True:
                    unpack(await asyncio.wait_for(ws.recv(), 30))
            except websockets.ConnectionClosed as exc:
                return exc.rcvd.code if exc.rcvd else None

    return asyncio.run(go())


def _cli_key(db: str) -> str:
    out = subprocess.run(
        [sys.executable, "-m", "app.cli", "keys", "create", "--name", "ops", "--role", "admin"],
        env={**os.environ, "SEMMAP_DATABASE_URL": db},
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    ).stdout
    return out.strip().splitlines()[-1]


def test_revoking_the_last_key_does_not_reopen_the_service(server_factory: Any, tmp_path: Path) -> None:
    db = f"sqlite:///{tmp_path / 'db.sqlite'}"
    server = server_factory(db).start()
    first = rest(server.http, "POST", "/api/v1/keys", body={"name": "ops", "role": "admin"})  # development mode
    _refused(server.http, "GET", "/api/v1/maps")
    rest(server.http, "DELETE", f"/api/v1/keys/{first['id']}", first["key"])

    # No key is active, but keys existed: nothing is let in, least of all a new admin key.
    message = _refused(server.http, "POST", "/api/v1/keys", body={"name": "intruder", "role": "admin"})
    assert "no API key is active" in message and "semmap keys create" in message
    _refused(server.http, "GET", "/api/v1/maps")
    _refused(server.http, "GET", "/api/v1/maps", first["key"])
    assert _stream_close_code(server.ws) == 4401
    assert rest(server.http, "GET", "/api/v1/health")["status"] == "ok"
    # Each change of mode is a warning in the log.
    _wait_for("the mode changes in the log", lambda: "keys -> locked" in server.log())
    log = server.log()
    assert "WARNING semmap.auth: authentication mode development: LOCAL DEVELOPMENT MODE" in log
    assert "WARNING semmap.auth: authentication mode development -> keys" in log
    assert "WARNING semmap.auth: authentication mode keys -> locked" in log

    # The operator's way back: a key made with the CLI on the database (seen within the key cache's 2 s).
    key = _cli_key(db)

    def admitted() -> bool:
        try:
            rest(server.http, "GET", "/api/v1/keys", key)
        except ClientError:
            return False
        return True

    _wait_for("the CLI's key to be accepted", admitted)
    assert "locked -> keys" in server.log()
    listed = rest(server.http, "GET", "/api/v1/keys", key)
    assert [k["name"] for k in listed] == ["ops", "ops"] and "intruder" not in str(listed)
    assert rest(server.http, "GET", "/api/v1/ready", key)["dev_mode"] is False

    # Revoked again and restarted: still refused, since the database shows that keys existed.
    rest(server.http, "DELETE", f"/api/v1/keys/{listed[-1]['id']}", key)
    server.stop()
    again = server_factory(db).start()
    _wait_for("the start-up mode in the log", lambda: "authentication mode locked" in again.log())
    _refused(again.http, "POST", "/api/v1/keys", body={"name": "intruder", "role": "admin"})
    again.stop()


@pytest.mark.parametrize("how", ["setting", "flag"])
def test_the_operator_may_allow_development_mode_after_keys_were_revoked(
    how: str, server_factory: Any, tmp_path: Path
) -> None:
    db = f"sqlite:///{tmp_path / 'db.sqlite'}"
    key = _cli_key(db)
    server = server_factory(db).start()
    keys = rest(server.http, "GET", "/api/v1/keys", key)
    rest(server.http, "DELETE", f"/api/v1/keys/{keys[0]['id']}", key)
    _refused(server.http, "GET", "/api/v1/maps")
    server.stop()

    allowed = (
        server_factory(db, SEMMAP_ALLOW_DEV_MODE="1") if how == "setting" else server_factory(db, "--allow-dev-mode")
    ).start()
    _wait_for("the start-up mode in the log", lambda: "authentication mode development" in allowed.log())
    assert "SEMMAP_ALLOW_DEV_MODE is set" in allowed.log()
    assert rest(allowed.http, "GET", "/api/v1/maps") == []
    assert rest(allowed.http, "GET", "/api/v1/ready")["dev_mode"] is True


def test_keys_have_existed_after_their_maps_were_deleted(server_factory: Any, db_url: str) -> None:
    """Every key limited to a map that is then deleted: the key rows go, the fact that keys existed stays."""
    server = server_factory(db_url).start()
    floor = rest(server.http, "POST", "/api/v1/maps", body={"name": "floor-1"})
    scoped = rest(server.http, "POST", "/api/v1/keys", body={"name": "ops", "role": "admin", "map_id": floor["id"]})
    rest(server.http, "DELETE", f"/api/v1/maps/{floor['id']}", scoped["key"])
    _refused(server.http, "GET", "/api/v1/maps")
    server.stop()

    server = server_factory(db_url).start()
    text = _refused(server.http, "GET", "/api/v1/maps")
    assert "no API key is active" in text
    assert "LOCAL DEVELOPMENT MODE" not in server.log()


def test_the_migration_keeps_that_keys_existed(db_url: str) -> None:
    """Upgrading a database from before the service_state table: its key rows (here a revoked one) say that
    keys existed, and that fact then outlives them; a database without keys says nothing."""
    from alembic import command
    from sqlalchemy import delete, insert

    from app.auth import KEYS_EXISTED, keys_existed
    from app.db.core import alembic_config, make_engine, session_factory
    from app.db.models import ApiKeyRow, ServiceStateRow, utcnow

    engine = make_engine(db_url)
    cfg = alembic_config(db_url)

    def migrate(to: str, down: bool = False) -> None:
        with engine.begin() as conn:
            cfg.attributes["connection"] = conn
            (command.downgrade if down else command.upgrade)(cfg, to)

    migrate("head")
    with session_factory(engine)() as db:
        assert db.get(ServiceStateRow, KEYS_EXISTED) is None and not keys_existed(db)
    migrate("0001", down=True)
    with engine.begin() as conn:
        row = {"name": "old", "key_hash": "0" * 64, "role": "admin", "created_at": utcnow(), "revoked_at": utcnow()}
        conn.execute(insert(ApiKeyRow).values(**row))
    migrate("head")
    with session_factory(engine)() as db:
        assert db.get(ServiceStateRow, KEYS_EXISTED) is not None
        db.execute(delete(ApiKeyRow))
        db.commit()
        assert keys_existed(db)
    engine.dispose()
