"""The query benchmark runs and its cached answers agree with the uncached baseline (no timing asserted)."""

from __future__ import annotations

import json
from pathlib import Path

from engine.query.bench import bench_query, bench_world


def test_the_bench_world_has_the_asked_landmarks_on_a_grid_of_the_asked_size() -> None:
    grid, landmarks = bench_world(size=150, n_landmarks=80, seed=3)
    assert (grid.width, grid.height) == (150, 150) and len(landmarks) == 80
    assert len({lm.id for lm in landmarks}) == 80


def test_cached_nearest_answers_equal_the_uncached_baseline(tmp_path: Path) -> None:
    lines: list[str] = []
    out = tmp_path / "bench" / "query.json"
    result = bench_query(size=150, n_landmarks=80, queries=24, baseline_queries=12, printer=lines.append, json_path=out)
    assert json.loads(out.read_text()) == json.loads(json.dumps(result, allow_nan=False))
    assert result["agree"] == "12/12"
    assert result["grid"] == [150, 150] and result["landmarks"] == 80 and result["queries"] == 24
    for key in ("p50_ms", "p95_ms", "baseline_p50_ms", "baseline_p95_ms", "ratio_p50", "ratio_p95"):
        assert result[key] > 0
    assert "p95" in lines[0] and "baseline" in lines[0]
