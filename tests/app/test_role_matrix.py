"""Every REST route (from the app's OpenAPI document) and both websockets, for every kind of key: who may,
who is refused (401 without a key or with a revoked one, 403 for a role that may not, 403/404 across maps
for a map-scoped key), and never a 500. One server, two small maps, no streaming."""

from __future__ import annotations

import asyncio
import json
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import websockets

from app.client import rest
from app.protocol import pack, unpack

PUBLIC, READ, OPERATOR, ADMIN = "public", "read", "operator", "admin"
ROUTES = {
    ("get", "/api/v1/health"): PUBLIC,
    ("get", "/api/v1/ready"): PUBLIC,
    ("get", "/api/v1/classes"): PUBLIC,
    ("get", "/api/v1/viewer"): READ,
    ("put", "/api/v1/viewer/focus"): READ,
    ("get", "/api/v1/maps"): READ,
    ("post", "/api/v1/maps"): ADMIN,
    ("post", "/api/v1/maps/import"): ADMIN,
    ("get", "/api/v1/maps/{map_ref}"): READ,
    ("delete", "/api/v1/maps/{map_ref}"): ADMIN,
    ("get", "/api/v1/maps/{map_ref}/occupancy.png"): READ,
    ("get", "/api/v1/maps/{map_ref}/export/map.yaml"): READ,
    ("get", "/api/v1/maps/{map_ref}/export/map.pgm"): READ,
    ("get", "/api/v1/maps/{map_ref}/landmarks"): READ,
    ("post", "/api/v1/maps/{map_ref}/landmarks"): OPERATOR,
    ("get", "/api/v1/maps/{map_ref}/landmarks.geojson"): READ,
    ("get", "/api/v1/maps/{map_ref}/query"): READ,
    ("get", "/api/v1/landmarks/{landmark_id}"): READ,
    ("get", "/api/v1/landmarks/{landmark_id}/evidence"): READ,
    ("get", "/api/v1/landmarks/{landmark_id}/evidence/{n}.jpg"): READ,
    ("patch", "/api/v1/landmarks/{landmark_id}"): OPERATOR,
    ("delete", "/api/v1/landmarks/{landmark_id}"): OPERATOR,
    ("post", "/api/v1/landmarks/{landmark_id}/merge"): OPERATOR,
    ("post", "/api/v1/landmarks/{landmark_id}/split"): OPERATOR,
    ("get", "/api/v1/robots"): READ,
    ("get", "/api/v1/robots/{robot_id}"): READ,
    ("get", "/api/v1/sessions"): READ,
    ("get", "/api/v1/sessions/{session_id}"): READ,
    ("get", "/api/v1/keys"): ADMIN,
    ("post", "/api/v1/keys"): ADMIN,
    ("delete", "/api/v1/keys/{key_id}"): ADMIN,
}
BODIES: dict[tuple[str, str], Any] = {
    ("post", "/api/v1/maps"): {"name": "made-by-the-matrix"},
    ("put", "/api/v1/viewer/focus"): {"map": "mine"},
    ("post", "/api/v1/keys"): {"name": "k", "role": "operator"},
    ("patch", "/api/v1/landmarks/{landmark_id}"): {"notes": "n"},
    ("post", "/api/v1/landmarks/{landmark_id}/merge"): {"other": 999999},
    ("post", "/api/v1/maps/{map_ref}/landmarks"): {
        "class_name": "bench",
        "footprint": {"cx": 1.0, "cy": 1.0, "length": 1.2, "width": 0.4, "yaw": 0.0},
        "z_max": 0.5,
    },
}


def _call(http: str, method: str, path: str, key: str | None, body: Any) -> int:
    headers = {"Authorization": f"Bearer {key}"} if key else {}
    data = None
    if body is not None:
        data, headers["Content-Type"] = json.dumps(body).encode(), "application/json"
    req = urllib.request.Request(http + path, data=data, method=method.upper(), headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return int(r.status)
    except urllib.error.HTTPError as exc:
        return int(exc.code)


async def _ws_close(url: str, key: str | None, hello: dict[str, Any] | None) -> int | None:
    q = f"?api_key={key}" if key else ""
    async with websockets.connect(url + q) as ws:
        try:
            if hello is not None:
                await ws.send(pack(hello))
                msg = unpack(await asyncio.wait_for(ws.recv(), 30))
                return 1000 if msg["type"] == "welcome" else -1
            await asyncio.wait_for(ws.recv(), 30)
            return 1000
        except websockets.ConnectionClosed as exc:
            return exc.rcvd.code if exc.rcvd else None


def test_every_route_for_every_kind_of_key(server_factory: Any, tmp_path: Path) -> None:
    server = server_factory(f"sqlite:///{tmp_path / 'semmap.db'}").start()
    admin = rest(server.http, "POST", "/api/v1/keys", body={"name": "admin", "role": "admin"})["key"]
    mine = rest(server.http, "POST", "/api/v1/maps", admin, {"name": "mine"})
    other = rest(server.http, "POST", "/api/v1/maps", admin, {"name": "other"})

    def key(body: dict[str, Any]) -> str:
        return str(rest(server.http, "POST", "/api/v1/keys", admin, body)["key"])

    revoked = rest(server.http, "POST", "/api/v1/keys", admin, {"name": "gone", "role": "admin"})
    rest(server.http, "DELETE", f"/api/v1/keys/{revoked['id']}", admin)
    keys: dict[str, tuple[str | None, str | None, int | None]] = {  # (key, role, map)
        "admin": (admin, "admin", None),
        "operator": (key({"name": "op", "role": "operator"}), "operator", None),
        "scoped operator": (key({"name": "sop", "role": "operator", "map_id": mine["id"]}), "operator", mine["id"]),
        "robot": (key({"name": "r", "role": "robot", "robot_id": "r", "any_map": True}), "robot", None),
        "scoped robot": (
            key({"name": "sr", "role": "robot", "robot_id": "sr", "map_id": mine["id"]}),
            "robot",
            mine["id"],
        ),
        "no key": (None, None, None),
        "revoked key": (revoked["key"], None, None),
    }

    openapi = rest(server.http, "GET", "/openapi.json")
    documented = {
        (m, p) for p, ops in openapi["paths"].items() for m in ops if m in ("get", "post", "patch", "delete", "put")
    }
    assert documented == set(ROUTES), f"routes without an expectation here: {documented ^ set(ROUTES)}"

    order = sorted(ROUTES, key=lambda r: r[0] == "delete")  # deletions last
    wrong = []
    for who, (k, role, scope) in keys.items():
        for target in (mine, other):
            for method, template in order:
                need = ROUTES[(method, template)]
                map_ref = (
                    target["name"] if template != "/api/v1/maps/{map_ref}" or method != "delete" else "no-such-map"
                )
                path = (
                    template.replace("{map_ref}", map_ref)
                    .replace("{landmark_id}", "999999")
                    .replace("{robot_id}", "nobody")
                    .replace("{session_id}", "999999")
                    .replace("{key_id}", "999999")
                    .replace("{n}", "999999")
                )
                if template.endswith("/query"):
                    path += "?q=nearest+door"
                status = _call(server.http, method, path, k, BODIES.get((method, template)))
                allowed = need == PUBLIC or (
                    role is not None and (role == "admin" or (need == READ and role == "operator") or need == role)
                )
                if status >= 500:
                    ok = False
                elif need == PUBLIC:
                    ok = status < 400 or status == 409
                elif role is None:
                    ok = status == 401
                elif not allowed:
                    ok = status == 403
                elif scope is not None and "{map_ref}" in template and target is other and role != "admin":
                    ok = status in (403, 404)
                else:
                    ok = status not in (401, 403)
                if not ok:
                    wrong.append(f"{who} {method.upper()} {path}: {status}")
    assert not wrong, "\n".join(wrong)

    # The websockets: the robot stream as robot r, the events stream (for operators and admins).
    async def sockets() -> list[str]:
        bad = []
        for who, (k, role, _scope) in keys.items():
            events = await _ws_close(f"{server.ws}/api/v1/events", k, None)
            want = 1000 if role in ("admin", "operator") else (4401 if role is None else 4403)
            if events != want:
                bad.append(f"{who} events: {events} (want {want})")
            stream = await _ws_close(f"{server.ws}/api/v1/robots/r/stream", k, {"type": "hello"})
            if role is None and stream != 4401:
                bad.append(f"{who} robot stream: {stream} (want 4401)")
            if role == "operator" and stream != 4403:
                bad.append(f"{who} robot stream: {stream} (want 4403)")
            if who == "scoped robot" and stream != 4403:  # it streams as sr, not r
                bad.append(f"{who} robot stream: {stream} (want 4403)")
        return bad

    bad = asyncio.run(sockets())
    assert not bad, "\n".join(bad)
