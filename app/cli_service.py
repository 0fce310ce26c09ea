"""``semmap serve``, ``semmap demo``, ``semmap robot sim``, ``semmap bench ingest``."""

from __future__ import annotations

from typing import Any


def add_service_commands(sub: Any) -> None:
    """Register the service commands on the top-level subparsers."""
    _ = sub
