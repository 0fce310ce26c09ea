"""``semmap map info|import``: map_server maps (YAML + PGM) described, and imported into the service's database
with, optionally, another system's landmarks."""

from __future__ import annotations

import argparse
from typing import Any

from app.cli.args import add_database_url, add_json
from app.cli.output import write_json


def cmd_map_info(args: argparse.Namespace) -> int:
    from engine.occupancy import OccupancyMap

    m = OccupancyMap.load(args.yaml)
    info = {
        "width": m.width,
        "height": m.height,
        "resolution": m.resolution,
        "origin": list(m.origin),
        "size_m": [m.width * m.resolution, m.height * m.resolution],
        "cells": m.counts(),
    }
    print(
        f"{args.yaml}: {m.width}x{m.height} cells @ {m.resolution} m "
        f"({info['size_m'][0]:.2f} x {info['size_m'][1]:.2f} m), origin {m.origin}; cells {info['cells']}"
    )
    write_json(args.json, info)
    return 0


def cmd_map_import(args: argparse.Namespace) -> int:
    from app.cli.database import sessions
    from app.query import import_map_files

    with sessions(args).begin() as db:
        row, added = import_map_files(db, args.yaml, args.name, args.landmarks, args.description)
        print(
            f"map {row.name!r} (id {row.id}): {row.width}x{row.height} cells @ {row.resolution} m"
            + (f", {added} landmarks imported from {args.landmarks}" if args.landmarks else "")
        )
    return 0


def register(sub: Any) -> None:
    mp = sub.add_parser("map", help="occupancy map files")
    mp_sub = mp.add_subparsers(dest="map_command", required=True, metavar="ACTION")
    mi = mp_sub.add_parser("info", help="size, origin and cell counts of a map_server YAML")
    mi.add_argument("yaml")
    add_json(mi, "the size, origin and cell counts")
    mi.set_defaults(func=cmd_map_info)

    mim = mp_sub.add_parser(
        "import",
        help="put a map_server map (and optionally another system's landmarks) into the database",
        description="Store MAP.yaml's occupancy grid as map NAME in the database named by SEMMAP_DATABASE_URL (a "
        "re-import replaces the grid); --landmarks adds the landmarks of a semantic_rectangles.yaml (the source "
        "paper's layout) to a map that has none.",
    )
    mim.add_argument("yaml", help="map_server YAML")
    mim.add_argument("--name", required=True, help="map name")
    mim.add_argument("--landmarks", default=None, metavar="RECTANGLES.yaml", help="semantic_rectangles.yaml")
    mim.add_argument("--description", default="")
    add_database_url(mim)
    mim.set_defaults(func=cmd_map_import)
