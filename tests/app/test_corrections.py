"""Operator corrections over REST persist, show in the history, and the registrar respects them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from app.client import ClientError, rest
from tests.app.helpers import messages, stream

pytestmark = pytest.mark.slow


def _near(a: dict[str, Any], b: dict[str, Any], tol: float = 0.5) -> bool:
    return (
        abs(a["footprint"]["cx"] - b["footprint"]["cx"]) < tol
        and abs(a["footprint"]["cy"] - b["footprint"]["cy"]) < tol
    )


def test_corrections_persist_and_hold(db_url: str, server_factory: Any, sequence_dir: Path) -> None:
    server = server_factory(db_url).start()
    src, hello, frames = messages(sequence_dir)
    first, rest_frames = frames[:100], frames[100:]
    stream(server.ws, src, hello, first)
    name = src.map_name
    lms = rest(server.http, "GET", f"/api/v1/maps/{name}/landmarks")
    assert len(lms) >= 3, lms
    gone, renamed, pinned = lms[0], lms[1], lms[2]
    new_class = "evacuation_box" if renamed["class_name"] != "evacuation_box" else "bench"

    rest(server.http, "DELETE", f"/api/v1/landmarks/{gone['id']}")
    out = rest(
        server.http, "PATCH", f"/api/v1/landmarks/{renamed['id']}", body={"class_name": new_class, "notes": "checked"}
    )
    assert (
        out["class_name"] == new_class and out["detected_class"] == renamed["class_name"] and out["notes"] == "checked"
    )
    assert [h["kind"] for h in out["history"]][-2:] == ["relabelled", "notes"]
    assert out["history"][-2]["actor"] == "operator:local-development"
    out = rest(server.http, "PATCH", f"/api/v1/landmarks/{pinned['id']}", body={"verified": True})
    assert out["verified"] is True
    with pytest.raises(ClientError, match="HTTP 400 invalid_input: unknown class 'sofa'"):
        rest(server.http, "PATCH", f"/api/v1/landmarks/{pinned['id']}", body={"class_name": "sofa"})
    with pytest.raises(ClientError, match="HTTP 404"):
        rest(server.http, "DELETE", "/api/v1/landmarks/99999")

    # The robot goes on (its session resumes after frame 99), the server restarts in between.
    server.stop()
    server.start()
    stream(server.ws, src, hello, rest_frames)
    after = rest(server.http, "GET", f"/api/v1/maps/{name}/landmarks")
    ids = {lm["id"] for lm in after}
    assert gone["id"] not in ids
    assert not [lm for lm in after if lm["class_name"] == gone["class_name"] and _near(lm, gone)], (
        "a deleted landmark was registered again"
    )
    again = {lm["id"]: lm for lm in after}
    assert again[renamed["id"]]["class_name"] == new_class, "the relabel did not survive new observations"
    assert not [
        lm
        for lm in after
        if lm["id"] != renamed["id"] and lm["class_name"] == renamed["class_name"] and _near(lm, renamed, 0.2)
    ]
    assert again[pinned["id"]]["verified"] is True
    deleted = rest(server.http, "GET", f"/api/v1/maps/{name}/landmarks?state=deleted")
    assert [d["id"] for d in deleted] == [gone["id"]]

    # Merge two, then split the result.
    a, b = after[0], after[1]
    merged = rest(server.http, "POST", f"/api/v1/landmarks/{a['id']}/merge", body={"other": b["id"]})
    assert merged["n_observations"] == a["n_observations"] + b["n_observations"]
    assert merged["history"][-1]["kind"] == "merged"
    live = {lm["id"] for lm in rest(server.http, "GET", f"/api/v1/maps/{name}/landmarks")}
    assert b["id"] not in live and a["id"] in live
    parts = rest(server.http, "POST", f"/api/v1/landmarks/{a['id']}/split?note=two%20bins%20side%20by%20side")
    assert len(parts) == 2 and all(p["class_name"] == merged["class_name"] for p in parts)
    for part in parts:  # the parts' history says why they were made
        history = rest(server.http, "GET", f"/api/v1/landmarks/{part['id']}")["history"]
        assert any(h["kind"] == "note" and h["detail"]["note"] == "two bins side by side" for h in history), history
    live = {lm["id"] for lm in rest(server.http, "GET", f"/api/v1/maps/{name}/landmarks")}
    assert a["id"] not in live and {p["id"] for p in parts} <= live


def test_notes_never_break_later_updates_of_the_landmark(db_url: str, server_factory: Any, sequence_dir: Path) -> None:
    """A note is history, not geometry: later frames still update the landmark, also when its history
    holds rows whose ``after`` is the note's text or whose detail is not a map (databases in use have them)."""
    from sqlalchemy import select

    from app.db.core import make_engine, session_factory
    from app.db.models import HistoryRow, LandmarkRow

    server = server_factory(db_url).start()
    src, hello, frames = messages(sequence_dir)
    name = src.map_name

    def observations() -> dict[int, int]:
        return {lm["id"]: lm["n_observations"] for lm in rest(server.http, "GET", f"/api/v1/maps/{name}/landmarks")}

    stream(server.ws, src, hello, frames[:20])  # three landmarks, all in view until about frame 30
    seen = observations()
    assert seen, "the first frames mapped nothing"
    for lid in seen:
        out = rest(server.http, "PATCH", f"/api/v1/landmarks/{lid}", body={"notes": f"checked {lid}"})
        assert out["notes"] == f"checked {lid}" and out["history"][-1]["kind"] == "notes"
    stats = stream(server.ws, src, hello, frames[20:30])
    assert stats.rejected == 0 and not stats.errors, stats.errors[:3]
    now = observations()
    assert any(now[lid] > n for lid, n in seen.items()), "no noted landmark was updated by later frames"
    lms = rest(server.http, "GET", f"/api/v1/maps/{name}/landmarks")
    assert all(lm["notes"] == f"checked {lm['id']}" for lm in lms if lm["id"] in seen)

    # History rows whose ``after`` is a string, or whose ``detail`` is not a map at all.
    engine = make_engine(db_url)
    try:
        with session_factory(engine).begin() as db:
            for i, row in enumerate(db.scalars(select(LandmarkRow).where(LandmarkRow.id.in_(list(now))))):
                detail: Any = {"before": None, "after": "legacy note"} if i % 2 == 0 else "legacy"
                db.add(HistoryRow(landmark_id=row.id, kind="notes", actor="operator:x", detail=detail))
    finally:
        engine.dispose()
    stats = stream(server.ws, src, hello, frames[30:45])
    assert stats.rejected == 0 and not stats.errors, stats.errors[:3]
    later = observations()
    assert any(later[lid] > n for lid, n in now.items()), "no landmark was updated after the legacy rows"
    for lid in later:
        history = rest(server.http, "GET", f"/api/v1/landmarks/{lid}")["history"]
        assert {"value": "legacy"} in [h["detail"] for h in history] or {"before": None, "after": "legacy note"} in [
            h["detail"] for h in history
        ]
    server.stop()
    assert "reloading the engine" not in server.log() and "could not save landmarks" not in server.log()
