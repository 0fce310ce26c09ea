"""``semmap model ...``: the detector's architecture, training, export, evaluation and benchmark."""

from __future__ import annotations

import argparse
from typing import Any


def add_model_commands(sub: Any) -> None:
    """Register ``semmap model`` on the top-level subparsers."""
    model = sub.add_parser("model", help="the MS-YOLO detector: info, train, export, eval, bench")
    model.add_subparsers(dest="model_command", required=True, metavar="ACTION")
    _ = argparse
