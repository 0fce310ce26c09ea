"""PATCH /api/v1/landmarks/{id} applies relabel, verify and notes together: all of them, or on a failure none,
in the database and in the map's registrar alike."""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import event

from app.main import create_app
from app.query import import_map_files
from app.service import Service
from app.settings import Settings

with warnings.catch_warnings():  # starlette's TestClient warns that it prefers httpx2
    warnings.simplefilter("ignore")
    from fastapi.testclient import TestClient


@pytest.fixture
def app_client(tmp_path: Path, fixtures: Path) -> Iterator[tuple[TestClient, Service]]:
    """An in-process service on SQLite holding the paper's map with its six landmarks (local development mode)."""
    settings = Settings(database_url=f"sqlite:///{tmp_path / 'semmap.db'}", viewer=False)
    svc = Service(settings)
    with svc.sessions.begin() as db:
        paper = fixtures / "paper-map1"
        import_map_files(db, paper / "map.yaml", "paper", paper / "semantic_rectangles.yaml")
    with TestClient(create_app(settings, svc), raise_server_exceptions=False) as client:
        yield client, svc


def _a_door(client: TestClient) -> dict[str, Any]:
    doors = client.get("/api/v1/maps/paper/landmarks?class=door").json()
    assert doors and doors[0]["verified"] is False and doors[0]["notes"] == ""
    detail: dict[str, Any] = client.get(f"/api/v1/landmarks/{doors[0]['id']}").json()
    return detail


def _engine_view(svc: Service, lm: dict[str, Any]) -> tuple[str, bool]:
    reg = svc.map_worker(lm["map_id"]).registrar
    (snap,) = [s for s in reg.landmarks(include_retired=True) if s.id == lm["engine_id"]]
    return snap.class_name, snap.verified


def test_relabel_verify_and_notes_are_stored_together(app_client: tuple[TestClient, Service]) -> None:
    client, svc = app_client
    door = _a_door(client)
    out = client.patch(f"/api/v1/landmarks/{door['id']}", json={"class_name": "bench", "verified": True, "notes": "n"})
    assert out.status_code == 200, out.text
    got = out.json()
    assert (got["class_name"], got["verified"], got["notes"]) == ("bench", True, "n")
    assert [h["kind"] for h in got["history"][len(door["history"]) :]] == ["relabelled", "verified", "notes"]
    assert _engine_view(svc, door) == ("bench", True)


def test_a_patch_whose_write_fails_changes_nothing(
    app_client: tuple[TestClient, Service], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The notes are the last write of the three; when the database refuses it, the relabel and the pin it
    came with are not kept either (not in the database, not in the registrar, and no event goes out)."""
    client, svc = app_client
    door = _a_door(client)
    published: list[dict[str, Any]] = []
    monkeypatch.setattr(svc.bus, "publish", published.append)

    def refuse_notes(_conn: Any, _cursor: Any, statement: str, *_args: Any) -> None:
        if statement.startswith("UPDATE landmarks") and "notes" in statement:
            raise RuntimeError("disk full")

    event.listen(svc.engine, "before_cursor_execute", refuse_notes)
    try:
        out = client.patch(
            f"/api/v1/landmarks/{door['id']}", json={"class_name": "bench", "verified": True, "notes": "checked"}
        )
    finally:
        event.remove(svc.engine, "before_cursor_execute", refuse_notes)
    assert out.status_code == 500 and out.json()["error"]["code"] == "internal_error", out.text
    assert client.get(f"/api/v1/landmarks/{door['id']}").json() == door
    assert _engine_view(svc, door) == ("door", False)
    assert published == []
    # The landmark still takes corrections, and the registrar and the database agree on it.
    out = client.patch(f"/api/v1/landmarks/{door['id']}", json={"verified": True})
    assert out.status_code == 200 and out.json()["class_name"] == "door" and out.json()["verified"] is True
