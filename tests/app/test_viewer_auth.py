"""The 3D view sits behind the service's keys: viser listens on loopback, the app proxies it under /viewer/."""

from __future__ import annotations

import asyncio
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import viser
import websockets

from app.client import ClientError, rest
from tests.app.conftest import free_port
from tests.app.helpers import cli


def _get(url: str, cookie: str | None = None) -> tuple[int, bytes, str | None]:
    req = urllib.request.Request(url, headers={"Cookie": cookie} if cookie else {})
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return r.status, r.read(), r.headers.get("Set-Cookie")
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read(), None


async def _first_message(ws_url: str, cookie: str | None) -> bytes | str:
    async with websockets.connect(
        ws_url,
        subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
        additional_headers={"Cookie": cookie} if cookie else None,
        open_timeout=30,
    ) as ws:
        return await asyncio.wait_for(ws.recv(), timeout=60)


def _refused_ws(ws_url: str, cookie: str | None) -> bool:
    try:
        asyncio.run(_first_message(ws_url, cookie))
    except websockets.ConnectionClosed as exc:
        return exc.rcvd is not None and exc.rcvd.code == 4401
    except websockets.InvalidStatus:
        return True
    return False


def _wait_for(what: str, cond: Callable[[], bool], timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.1)


@pytest.mark.slow
def test_the_3d_view_needs_a_key_and_dies_with_it(server_factory: Any, tmp_path: Path, fixtures: Path) -> None:
    db = f"sqlite:///{tmp_path / 'semmap.db'}"
    paper = fixtures / "paper-map1"  # a map with landmarks (the source paper's), for the focus checks below
    imported = cli(db, "map", "import", str(paper / "map.yaml"), "--name", "paper",
                   "--landmarks", str(paper / "semantic_rectangles.yaml"))  # fmt: skip
    assert imported.returncode == 0, imported.stderr
    server = server_factory(db, SEMMAP_VIEWER="1", SEMMAP_VIEWER_PORT=str(free_port())).start()
    admin = rest(server.http, "POST", "/api/v1/keys", body={"name": "ops", "role": "admin"})["key"]
    ws_url = server.http.replace("http://", "ws://") + "/viewer"

    # No token, a made-up token: refused, page and websocket alike.
    assert _get(server.http + "/viewer/")[0] == 401
    assert _get(server.http + "/viewer/?token=guess")[0] == 401
    assert _refused_ws(ws_url, None) and _refused_ws(ws_url, "semmap_viewer=guess")
    with pytest.raises(ClientError, match="401"):
        rest(server.http, "GET", "/api/v1/viewer")

    # The dashboard's way in: a token for the key, then a cookie for the viser client's websocket.
    v = rest(server.http, "GET", "/api/v1/viewer", admin)
    assert v["enabled"] and v["url"].startswith("/viewer/?token=")
    status, body, set_cookie = _get(server.http + v["url"])
    assert status == 200 and b"<html" in body.lower() and set_cookie and "HttpOnly" in set_cookie
    cookie = set_cookie.split(";")[0]
    assert isinstance(asyncio.run(_first_message(ws_url, cookie)), bytes)  # viser's scene, through the proxy
    for odd in ("/viewer/a%20b", "/viewer/%C3%A9", "/viewer/..%2F..%2Fetc"):  # odd paths are refused, never a 500
        assert _get(server.http + odd, cookie)[0] in (400, 404, 502), odd

    # A key limited to one map cannot open a view of every map.
    rest(server.http, "POST", "/api/v1/maps", admin, body={"name": "lobby"})
    scoped = rest(server.http, "POST", "/api/v1/keys", admin, body={"name": "bob", "role": "operator", "map_id": 2})
    with pytest.raises(ClientError, match="403"):
        rest(server.http, "GET", "/api/v1/viewer", scoped["key"])
    with pytest.raises(ClientError, match="403"):  # nor choose what everyone watching it sees
        rest(server.http, "PUT", "/api/v1/viewer/focus", scoped["key"], body={"map": "lobby"})

    # What the dashboard sends when its operator selects: the map shown; an unknown map or a landmark that is
    # not the map's is a 404 that changes nothing.
    paper_lm = rest(server.http, "GET", "/api/v1/maps/paper/landmarks", admin)[0]
    rest(server.http, "PUT", "/api/v1/viewer/focus", admin, body={"map": "paper", "landmark_id": paper_lm["id"]})

    def shown() -> tuple[int | None, int | None]:
        v = rest(server.http, "GET", "/api/v1/viewer", admin)
        return v["map_id"], v["landmark_id"]

    _wait_for("the 3D view to show the map", lambda: shown() == (paper_lm["map_id"], paper_lm["id"]))
    for body, status in [
        ({"map": "nowhere"}, "404"),
        ({"map": "lobby", "landmark_id": paper_lm["id"]}, "404"),  # another map's landmark
        ({"map": "paper", "landmark_id": 999999}, "404"),
        ({"map": "paper", "landmark": 7}, "422"),
    ]:
        with pytest.raises(ClientError, match=status):
            rest(server.http, "PUT", "/api/v1/viewer/focus", admin, body=body)
    assert shown() == (paper_lm["map_id"], paper_lm["id"]), "a refused focus changed what the 3D view shows"
    rest(server.http, "PUT", "/api/v1/viewer/focus", admin, body={"map": "lobby"})  # by name; ids work too
    _wait_for("the 3D view to show the other map", lambda: shown()[0] != paper_lm["map_id"])

    # Revoke the key: its token opens nothing any more, and a view open at that moment is closed.
    mine = next(k for k in rest(server.http, "GET", "/api/v1/keys", admin) if k["name"] == "ops")
    other = rest(server.http, "POST", "/api/v1/keys", admin, body={"name": "ops2", "role": "admin"})["key"]

    async def open_view_outlives() -> int | None:
        async with websockets.connect(
            ws_url, subprotocols=[f"viser-v{viser.__version__}"],  # type: ignore[list-item]
            additional_headers={"Cookie": cookie}, open_timeout=30,
        ) as ws:  # fmt: skip
            await ws.recv()
            rest(server.http, "DELETE", f"/api/v1/keys/{mine['id']}", other)
            try:
                while True:
                    await asyncio.wait_for(ws.recv(), timeout=120)
            except websockets.ConnectionClosed as exc:
                return exc.rcvd.code if exc.rcvd else None

    assert asyncio.run(open_view_outlives()) == 4401
    _wait_for("the revoked key's token to be refused", lambda: _get(server.http + "/viewer/", cookie)[0] == 401)
    assert _refused_ws(ws_url, cookie)
