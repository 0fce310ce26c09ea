"""Queries on a stored map: `semmap map import` + `semmap query` (CLI) and the REST endpoint."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

from app.client import ClientError, rest
from tests.app.helpers import cli


@pytest.fixture
def paper_db(tmp_path: Path, fixtures: Path) -> str:
    db = f"sqlite:///{tmp_path / 'q.db'}"
    paper = fixtures / "paper-map1"
    r = cli(db, "map", "import", str(paper / "map.yaml"), "--landmarks", str(paper / "semantic_rectangles.yaml"),
            "--name", "paper")  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert "6 landmarks imported" in r.stdout
    return db


def test_cli_query_json(paper_db: str) -> None:
    r = cli(paper_db, "query", "nearest fire extinguisher", "--map", "paper", "--at", "0,0", "--json", "-")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["parse"]["intent"] == "nearest" and out["parse"]["class"] == "fire_extinguisher"
    assert out["landmark"]["class"] == "fire_extinguisher"
    goal = out["goal"]
    assert goal["header"]["frame_id"] == "map"
    q = goal["pose"]["orientation"]
    assert math.isclose(q["x"] ** 2 + q["y"] ** 2 + q["z"] ** 2 + q["w"] ** 2, 1.0, abs_tol=1e-6)
    assert out["travel_m"] >= out["straight_line_m"] - 0.5 * 0.05 * math.sqrt(2)
    assert out["path"]["points"][0] == pytest.approx([0.0, 0.0], abs=0.05)
    # A re-import replaces the grid and does not duplicate the landmarks.
    r2 = cli(paper_db, "query", "how many doors", "--map", "paper")
    assert r2.returncode == 0 and "2 doors" in r2.stdout


def test_cli_query_errors(paper_db: str) -> None:
    r = cli(paper_db, "query", "nearest sofa", "--map", "paper", "--at", "0,0")
    assert r.returncode == 2 and "known classes: door, rubbish_bin" in r.stderr
    r = cli(paper_db, "query", "nearest door", "--map", "nowhere", "--at", "0,0")
    assert r.returncode == 2 and "no map 'nowhere' in " in r.stderr and "maps there: paper" in r.stderr


@pytest.mark.slow
def test_rest_query(paper_db: str, server_factory: Any) -> None:
    server = server_factory(paper_db).start()
    out = rest(server.http, "GET", "/api/v1/maps/paper/query?q=closest%20extinguisher&x=0&y=0")
    assert out["landmark"]["class"] == "fire_extinguisher" and out["goal"] and out["map"]["name"] == "paper"
    lid = out["landmark"]["id"]
    assert rest(server.http, "GET", f"/api/v1/landmarks/{lid}")["class_name"] == "fire_extinguisher"
    by_id = rest(server.http, "GET", f"/api/v1/maps/paper/query?q=go%20to%20landmark%20{lid}&x=0&y=0")
    assert by_id["landmark"]["id"] == lid
    with pytest.raises(ClientError, match="HTTP 400 invalid_input: give both x and y"):
        rest(server.http, "GET", "/api/v1/maps/paper/query?q=nearest%20door&x=1")
    with pytest.raises(ClientError, match="HTTP 400 invalid_query"):
        rest(server.http, "GET", "/api/v1/maps/paper/query?q=nearest%20door%20to%20robot%207")
    with pytest.raises(ClientError, match=r"HTTP 400 invalid_query: .*known classes"):
        rest(server.http, "GET", "/api/v1/maps/paper/query?q=where%20is%20the%20sofa")
