"""``semmap bench ingest``: the whole service path for one robot, measured."""

from __future__ import annotations

from typing import Any


def add_bench_ingest(bench_sub: Any) -> None:
    _ = bench_sub
