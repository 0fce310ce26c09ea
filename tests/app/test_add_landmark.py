"""An operator adds what the detector missed and moves or resizes a box, over REST: the boxes stand as drawn,
the robot's sightings join them (never a second landmark), and both hold across a restart."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest

from app.client import ClientError, rest
from app.simrobot import ensure_map
from tests.app.helpers import messages, stream

pytestmark = pytest.mark.slow


def _box(o: Any) -> dict[str, Any]:
    fp = o.footprint
    return {
        "class_name": o.class_name,
        "footprint": {"cx": fp.cx, "cy": fp.cy, "length": fp.length, "width": fp.width, "yaw": fp.yaw},
        "z_min": o.z_min,
        "z_max": o.z_max,
    }


def _same_box(lm: dict[str, Any], box: dict[str, Any]) -> bool:
    a, b = lm["footprint"], box["footprint"]
    turned = abs(math.remainder(a["yaw"] - b["yaw"], math.pi)) < 1e-3
    return (
        turned
        and all(abs(a[k] - b[k]) < 1e-3 for k in ("cx", "cy", "length", "width"))
        and abs(lm["z_min"] - box["z_min"]) < 1e-3
        and abs(lm["z_max"] - box["z_max"]) < 1e-3
    )


def test_added_boxes_absorb_the_robots_sightings(db_url: str, server_factory: Any, sequence_dir: Path) -> None:
    server = server_factory(db_url).start()
    src, hello, frames = messages(sequence_dir)
    name = ensure_map(server.http, src)["name"]
    truth = [o.ground_truth() for o in src.world.objects if o.detectable]
    # The operator draws every object of the building before the robot has mapped any of it.
    boxes = {}
    for o in truth:
        out = rest(server.http, "POST", f"/api/v1/maps/{name}/landmarks", body={**_box(o), "note": "walked past it"})
        assert out["verified"] and out["drawn"] and _same_box(out, _box(o)), out
        assert [h["kind"] for h in out["history"]] == ["added", "note"]
        boxes[out["id"]] = _box(o)

    stream(server.ws, src, hello, frames[:100])
    lms = rest(server.http, "GET", f"/api/v1/maps/{name}/landmarks")
    assert {lm["id"] for lm in lms} == set(boxes), "a drawn object was registered a second time (or one was lost)"
    seen = [lm for lm in lms if lm["n_observations"] > 0]
    assert len(seen) >= 3, "the robot's sightings did not join the drawn landmarks"
    assert all(_same_box(lm, boxes[lm["id"]]) for lm in lms), "a sighting changed a drawn box"

    # Moved 0.1 m and made taller; the server restarts, the robot goes on.
    target = seen[0]
    moved = {**boxes[target["id"]]["footprint"]}
    moved["cx"] += 0.1
    out = rest(server.http, "PATCH", f"/api/v1/landmarks/{target['id']}", body={"footprint": moved, "z_max": 2.0})
    assert out["history"][-1]["kind"] == "reshaped" and out["footprint"]["cx"] == pytest.approx(moved["cx"], abs=1e-3)
    boxes[target["id"]] = {**boxes[target["id"]], "footprint": moved, "z_max": 2.0}
    server.stop()
    server.start()
    stream(server.ws, src, hello, frames[100:])
    after = rest(server.http, "GET", f"/api/v1/maps/{name}/landmarks")
    assert {lm["id"] for lm in after} == set(boxes)
    assert all(_same_box(lm, boxes[lm["id"]]) for lm in after), "a drawn box did not survive a restart and sightings"

    # Bad boxes are refused and change nothing.
    bad = {**_box(truth[0]), "z_min": 1.0, "z_max": 0.5}
    with pytest.raises(ClientError, match=r"HTTP 400 invalid_input: .*z_min < z_max"):
        rest(server.http, "POST", f"/api/v1/maps/{name}/landmarks", body=bad)
    with pytest.raises(ClientError, match="HTTP 400 invalid_input: unknown class 'sofa'"):
        rest(server.http, "POST", f"/api/v1/maps/{name}/landmarks", body={**_box(truth[0]), "class_name": "sofa"})
    flat = {**boxes[target["id"]]["footprint"], "width": 0.0}
    with pytest.raises(ClientError, match=r"HTTP 400 invalid_input: .*sides"):
        rest(server.http, "PATCH", f"/api/v1/landmarks/{target['id']}", body={"footprint": flat})
    with pytest.raises(ClientError, match="HTTP 404"):
        rest(server.http, "POST", "/api/v1/maps/no-such-map/landmarks", body=_box(truth[0]))
    final = rest(server.http, "GET", f"/api/v1/maps/{name}/landmarks")
    assert {lm["id"] for lm in final} == set(boxes)
    assert all(_same_box(lm, boxes[lm["id"]]) for lm in final)
