"""The whole service: a real uvicorn server on loopback, the real client, a real database."""

from __future__ import annotations

import asyncio
import json
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

import pytest

from app.client import RobotClient, rest, stream_frames
from app.simrobot import ensure_map
from tests.app.helpers import messages, offline_landmarks, stream

pytestmark = pytest.mark.slow


def _get(url: str) -> Any:
    with urllib.request.urlopen(url, timeout=30) as r:
        return json.loads(r.read())


def _landmarks(server: Any, map_name: str) -> list[dict[str, Any]]:
    return _get(f"{server.http}/api/v1/maps/{map_name}/landmarks")


def test_streamed_landmarks_equal_offline_engine(db_url: str, server_factory: Any, sequence_dir: Path) -> None:
    src, hello, frames = messages(sequence_dir)
    expected = offline_landmarks(hello, frames, grid=src.world.occupancy())
    assert len(expected) >= 4, "the recorded patrol should confirm several landmarks"

    server = server_factory(db_url).start()
    stats = stream(server.ws, src, hello, frames)
    assert stats.accepted == len(frames) and stats.dropped == 0 and stats.rejected == 0, stats

    served = _landmarks(server, src.map_name)
    assert [(lm["engine_id"], lm["class_name"]) for lm in served] == [(lm.id, lm.class_name) for lm in expected]
    for got, want in zip(served, expected, strict=True):
        fp = got["footprint"]
        assert fp["cx"] == pytest.approx(want.footprint.cx, abs=1e-9)
        assert fp["cy"] == pytest.approx(want.footprint.cy, abs=1e-9)
        assert fp["length"] == pytest.approx(want.footprint.length, abs=1e-9)
        assert got["n_observations"] == want.n_observations
    robots = _get(f"{server.http}/api/v1/robots")
    assert robots[0]["frames_processed"] == len(frames)
    sessions = _get(f"{server.http}/api/v1/sessions?robot=r1")
    assert sessions[0]["last_seq"] == frames[-1]["seq"]
    assert sessions[0]["landmarks_created"] >= len(expected)


def test_sigkill_mid_stream_loses_no_confirmed_landmark(db_url: str, server_factory: Any, sequence_dir: Path) -> None:
    src, hello, frames = messages(sequence_dir)
    expected = offline_landmarks(hello, frames, grid=src.world.occupancy())
    server = server_factory(db_url).start()
    ensure_map(server.ws, src)
    confirmed_before: list[dict[str, Any]] = []
    killed = threading.Event()

    def killer() -> None:
        # Kill once a few landmarks are confirmed and the stream is well under way.
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                lms = _landmarks(server, src.map_name)
            except OSError:
                lms = []
            if len(lms) >= 3:
                confirmed_before.extend(lms)
                server.kill()
                killed.set()
                server.start()
                return
            time.sleep(0.05)

    async def go() -> Any:
        async with RobotClient(server.ws, "r1", hello) as client:
            # A camera's pace, so the kill lands mid-stream.
            return await stream_frames(client, frames, rate_hz=40, window=4, reconnect_s=90)

    t = threading.Thread(target=killer)
    t.start()
    stats = asyncio.run(go())
    t.join()
    assert killed.is_set(), "the server was never killed: the test did not test anything"
    assert stats.reconnects >= 1

    after = _landmarks(server, src.map_name)
    ids_after = [lm["engine_id"] for lm in after]
    assert len(ids_after) == len(set(ids_after))
    for lm in confirmed_before:
        assert ids_after.count(lm["engine_id"]) == 1, f"landmark {lm['engine_id']} lost or doubled"
    # Nothing registered twice: at most one landmark per ground-truth object class-wise near each expected one.
    for a in after:
        twins = [
            b
            for b in after
            if b is not a
            and b["class_name"] == a["class_name"]
            and abs(b["footprint"]["cx"] - a["footprint"]["cx"]) < 0.3
            and abs(b["footprint"]["cy"] - a["footprint"]["cy"]) < 0.3
        ]
        assert not twins, f"landmark {a['engine_id']} registered twice: {twins}"
    # Mapping continued after the restart: the patrol's later landmarks are there too.
    assert len(after) >= len(expected) - 1
    session = _get(f"{server.http}/api/v1/sessions?robot=r1")
    assert len(session) == 1 and session[0]["last_seq"] == frames[-1]["seq"]


def test_rest_maps_and_exports(server_factory: Any, tmp_path: Path, fixtures: Path, sequence_dir: Path) -> None:
    server = server_factory(f"sqlite:///{tmp_path / 'x.db'}").start()
    paper = fixtures / "paper-map1"
    files = {
        "yaml": ("map.yaml", (paper / "map.yaml").read_bytes()),
        "image": ("map.pgm", (paper / "map.pgm").read_bytes()),
    }
    m = rest(server.http, "POST", "/api/v1/maps/import", files=files, fields={"name": "paper-floor"})
    assert m["has_grid"] and m["width"] > 0 and m["resolution"] == pytest.approx(0.05)
    assert [x["name"] for x in rest(server.http, "GET", "/api/v1/maps")] == ["paper-floor"]
    with urllib.request.urlopen(f"{server.http}/api/v1/maps/paper-floor/occupancy.png") as r:
        assert r.headers["content-type"] == "image/png" and r.read()[:4] == b"\x89PNG"
    yml = urllib.request.urlopen(f"{server.http}/api/v1/maps/{m['id']}/export/map.yaml").read().decode()
    assert "resolution: 0.05" in yml and "image: map.pgm" in yml
    # Round trip: the exported files load as the original does.
    import numpy as np

    from engine.occupancy.mapio import OccupancyMap

    (tmp_path / "map.yaml").write_text(yml)
    (tmp_path / "map.pgm").write_bytes(
        urllib.request.urlopen(f"{server.http}/api/v1/maps/paper-floor/export/map.pgm").read()
    )
    assert np.array_equal(OccupancyMap.load(tmp_path / "map.yaml").data, OccupancyMap.load(paper / "map.yaml").data)

    # Errors: one shape, 4xx, a message a person can act on.
    with pytest.raises(Exception, match="HTTP 409 conflict"):
        rest(server.http, "POST", "/api/v1/maps", body={"name": "paper-floor"})
    with pytest.raises(Exception, match="HTTP 404 not_found: no map 'nope'; maps: paper-floor"):
        rest(server.http, "GET", "/api/v1/maps/nope")
    with pytest.raises(Exception, match="HTTP 400 invalid_map"):
        rest(
            server.http,
            "POST",
            "/api/v1/maps/import",
            files={"yaml": ("m.yaml", b"image: x.pgm\nresolution: 0.05\n"), "image": ("x.pgm", b"P5 junk")},
            fields={"name": "bad"},
        )
    with pytest.raises(Exception, match="HTTP 422 invalid_input"):
        rest(server.http, "POST", "/api/v1/maps", body={"name": ""})

    src, hello, frames = messages(sequence_dir, 120)
    stream(server.ws, src, hello, frames)
    lms = rest(server.http, "GET", f"/api/v1/maps/{src.map_name}/landmarks")
    assert lms
    gj = json.loads(urllib.request.urlopen(f"{server.http}/api/v1/maps/{src.map_name}/landmarks.geojson").read())
    assert gj["type"] == "FeatureCollection" and len(gj["features"]) == len(lms)
    ring = gj["features"][0]["geometry"]["coordinates"][0]
    assert len(ring) == 5 and ring[0] == ring[-1]
    cls = lms[0]["class_name"]
    only = rest(server.http, "GET", f"/api/v1/maps/{src.map_name}/landmarks?class={cls}")
    assert only and all(x["class_name"] == cls for x in only)
    fp = lms[0]["footprint"]
    box = f"{fp['cx'] - 0.01},{fp['cy'] - 0.01},{fp['cx'] + 0.01},{fp['cy'] + 0.01}"
    assert [x["id"] for x in rest(server.http, "GET", f"/api/v1/maps/{src.map_name}/landmarks?bbox={box}")] == [
        lms[0]["id"]
    ]
    unknown_class = r"HTTP 422 invalid_input: request does not validate: query.class: .*door\|rubbish_bin"
    with pytest.raises(Exception, match=unknown_class):
        rest(server.http, "GET", f"/api/v1/maps/{src.map_name}/landmarks?class=sofa")
    with pytest.raises(Exception, match="HTTP 400 invalid_input: bbox"):
        rest(server.http, "GET", f"/api/v1/maps/{src.map_name}/landmarks?bbox=1,2,3")
    detail = rest(server.http, "GET", f"/api/v1/landmarks/{lms[0]['id']}")
    assert detail["history"][0]["kind"] == "created" and detail["history"][0]["session_id"] == 1
    metrics = urllib.request.urlopen(f"{server.http}/metrics").read().decode()
    assert 'semmap_frames_total{robot="r1",status="processed"} 120.0' in metrics
    ready = rest(server.http, "GET", "/api/v1/ready")
    assert ready["ready"] and ready["schema_revision"] == "0005" and ready["dev_mode"]
    openapi = rest(server.http, "GET", "/openapi.json")
    assert "ErrorOut" in openapi["components"]["schemas"]
    for path, ops in openapi["paths"].items():
        for op in ops.values():
            assert "200" in op["responses"] or "201" in op["responses"] or "204" in op["responses"], path
            if op.get("parameters") or op.get("requestBody"):
                assert "422" in op["responses"], f"{path}: error responses undocumented"
                assert op["responses"]["422"]["content"]["application/json"]["schema"]["$ref"].endswith("ErrorOut")
