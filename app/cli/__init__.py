"""The ``semmap`` command line: one module per command group, each with ``register(sub)`` adding its parsers.

==============================  =====================================================================
module                          commands
==============================  =====================================================================
``bench``                       ``bench engine``, ``bench ingest``, ``bench query``
``imports``                     ``import paper``, ``rgbd`` (other systems' maps and RGB-D folders)
``evaluate``                    ``eval``
``sim``                         ``sim record``, ``sim replay``, ``sim dataset``
``maps``                        ``map info``, ``map import``
``model``                       ``model info|train|export|eval|bench|set-conf|set-confirm|apply-sweep|dataset``
``serve``                       ``serve``, ``demo``
``robot``                       ``robot sim``
``query``                       ``query``
``keys``                        ``keys create``, ``keys list``
``ros``                         ``replay``, ``ros2 bridge``, ``export ros``
==============================  =====================================================================

Shared argument types live in ``args``, JSON output in ``output``. The algorithms live in ``engine`` (and the
service in ``app``): a command parses, calls them and prints. Building the parser imports only the standard
library and these modules, so ``semmap --help`` stays fast; each command imports what it needs when it runs.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from contextlib import nullcontext

from app.cli import bench, evaluate, imports, keys, maps, model, query, robot, ros, serve, sim
from app.cli.output import json_on_stdout

GROUPS = (bench, imports, evaluate, sim, maps, model, serve, robot, query, keys, ros)
"""Command modules in the order ``semmap --help`` lists their commands."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="semmap",
        description="semmap: semantic landmark maps for indoor service robots.",
    )
    parser.add_argument("--version", action="version", version="semmap 0.1.0")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for group in GROUPS:
        group.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; returns its exit code (2 for a refused input, 130 for Ctrl-C)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    args.command_line = tuple(argv)  # as given: `semmap model train ...` hands it to the training environment
    from engine.errors import SemmapError

    try:
        with json_on_stdout() if getattr(args, "json", None) == "-" else nullcontext():
            return int(args.func(args))
    except (SemmapError, FileNotFoundError) as exc:
        print(f"semmap: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("semmap: interrupted", file=sys.stderr)
        return 130


__all__ = ["build_parser", "main"]
