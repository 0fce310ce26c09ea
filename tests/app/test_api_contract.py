"""The REST API as its OpenAPI document states it: what anonymous callers see, strict bodies, map references."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Any

import pytest

from app.client import ClientError, rest


def _status(url: str, method: str, path: str, key: str | None = None, body: Any = None) -> int:
    try:
        rest(url, method, path, key, body)
    except ClientError as exc:
        assert exc.status is not None, exc
        return exc.status
    return 200


@pytest.fixture
def server(server_factory: Any, tmp_path: Path) -> Any:
    return server_factory(f"sqlite:///{tmp_path / 'semmap.db'}").start()


def test_ready_shows_only_ready_to_a_caller_without_a_key(server: Any) -> None:
    dev = rest(server.http, "GET", "/api/v1/ready")
    assert dev["ready"] is True and dev["dev_mode"] is True  # local development: everyone is admin
    key = rest(server.http, "POST", "/api/v1/keys", body={"name": "ops", "role": "admin"})["key"]
    anonymous = rest(server.http, "GET", "/api/v1/ready")
    assert anonymous["ready"] is True
    assert all(anonymous[k] is None for k in ("database", "schema_revision", "detector", "dev_mode")), anonymous
    full = rest(server.http, "GET", "/api/v1/ready", key)
    assert full["ready"] is True and full["dev_mode"] is False and "semmap.db" in full["database"]
    assert _status(server.http, "GET", "/api/v1/ready", "not-a-key") == 200  # a probe never fails on a key


def test_a_map_reference_in_unicode_digits_is_a_404_not_a_500(server: Any) -> None:
    rest(server.http, "POST", "/api/v1/maps", body={"name": "lobby"})
    for ref in ("\u00b9", "\u0661", "\uff11", "1\u00b2"):  # superscript one, Arabic-Indic one, fullwidth one
        path = "/api/v1/maps/" + urllib.parse.quote(ref)
        assert _status(server.http, "GET", path) == 404, ref
        assert _status(server.http, "GET", path + "/landmarks") == 404, ref
        assert _status(server.http, "GET", path + "/query?q=nearest%20door") == 404, ref
    assert rest(server.http, "GET", "/api/v1/maps/1")["name"] == "lobby"


def test_a_method_the_api_lacks_is_a_405_naming_those_it_has(server: Any) -> None:
    """Under /api/ the dashboard's files never answer: a path the API has with another method is a 405 with the
    documented methods in Allow (the most literal path: /maps/import is POST, not the GET of /maps/{map_ref}); a
    path it does not have is a 404; the dashboard's own files are GET only."""

    def allow(method: str, path: str) -> tuple[int, str | None]:
        req = urllib.request.Request(server.http + path, method=method)
        try:
            with urllib.request.urlopen(req, timeout=30) as r:
                return r.status, r.headers.get("Allow")
        except urllib.error.HTTPError as err:
            return err.code, err.headers.get("Allow")

    assert allow("GET", "/api/v1/viewer/focus") == (405, "PUT")
    assert allow("GET", "/api/v1/landmarks/7/merge") == (405, "POST")
    assert allow("OPTIONS", "/api/v1/maps/import") == (405, "POST")
    assert allow("PUT", "/api/v1/maps") == (405, "GET, POST")
    assert allow("GET", "/api/v1/no-such-thing")[0] == 404
    assert allow("POST", "/index.html") == (405, "GET, HEAD")


def test_unknown_fields_in_a_body_are_refused(server: Any) -> None:
    assert _status(server.http, "POST", "/api/v1/maps", body={"name": "lobby", "colour": "red"}) == 422
    assert _status(server.http, "POST", "/api/v1/keys", body={"name": "k", "role": "admin", "scope": "all"}) == 422
    assert rest(server.http, "GET", "/api/v1/maps") == []
    assert _status(server.http, "PATCH", "/api/v1/landmarks/1", body={"label": "lobby bench"}) == 422


def test_the_robot_is_named_robot_id_everywhere(server: Any) -> None:
    rest(server.http, "POST", "/api/v1/maps", body={"name": "lobby"})
    assert rest(server.http, "GET", "/api/v1/sessions?robot_id=r9") == []
    assert rest(server.http, "GET", "/api/v1/sessions?robot=r9") == []  # the older spelling still works
    assert _status(server.http, "GET", "/api/v1/sessions?robot_id=r1&robot=r2") == 400
    # A robot that is not connected is named in the error, whichever spelling asked for it.
    for name in ("robot_id", "robot"):
        try:
            rest(server.http, "GET", f"/api/v1/maps/lobby/query?q=nearest%20door&{name}=r9")
        except ClientError as exc:
            assert exc.status == 400 and "r9" in str(exc), exc
        else:
            pytest.fail(f"a query from an unknown robot ({name}=r9) was answered")


def test_api_docs_load_without_internet(server: Any) -> None:
    for page in ("/docs", "/redoc"):
        with urllib.request.urlopen(server.http + page, timeout=30) as r:
            html = r.read().decode()
        assets = re.findall(r'(?:src|href)="([^"]+)"', html) + re.findall(r"url: '([^']+)'", html)
        assert assets, html
        for url in assets:
            assert not url.startswith(("http://", "https://", "//")), f"{page} loads {url} from outside"
            if url.endswith((".js", ".css")):
                with urllib.request.urlopen(server.http + url, timeout=30) as r:
                    assert r.status == 200 and len(r.read()) > 10_000, url


def test_keys_sent_in_the_query_never_reach_the_access_log(server: Any) -> None:
    key = rest(server.http, "POST", "/api/v1/keys", body={"name": "ops", "role": "admin"})["key"]
    with urllib.request.urlopen(f"{server.http}/api/v1/maps?api_key={key}", timeout=30) as r:
        assert r.status == 200
    marker = "/api/v1/maps?api_key=***"

    deadline = time.monotonic() + 60
    while marker not in server.log() and time.monotonic() < deadline:
        time.sleep(0.1)
    assert marker in server.log()
    assert key not in server.log()


def test_a_busy_port_is_refused_before_the_database_is_touched(tmp_path: Path) -> None:
    db = tmp_path / "untouched.db"
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        out = subprocess.run(
            [sys.executable, "-m", "app.cli", "serve", "--host", "127.0.0.1", "--port", str(port),
             "--database", f"sqlite:///{db}"],
            capture_output=True, text=True, timeout=120, env={**os.environ, "SEMMAP_VIEWER": "0"},
        )  # fmt: skip
    assert out.returncode != 0 and f"127.0.0.1:{port} is already in use" in out.stderr, out.stderr
    assert not db.exists()
