"""``semmap query``: a plain-words question about a map in the service's database, answered as the REST API
answers it (``app.query.MapQueries``)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

from app.cli import args as types
from app.cli.args import add_database_url, add_json
from app.cli.output import write_json


def cmd_query(args: argparse.Namespace) -> int:
    from sqlalchemy import select

    from app.cli.database import sessions
    from app.db.models import MapRow
    from app.query import MapQueries

    factory = sessions(args)
    with factory() as db:
        row = db.scalars(select(MapRow).where(MapRow.name == args.map)).first()
        if row is None:
            names = list(db.scalars(select(MapRow.name).order_by(MapRow.name)))
            where = factory.kw["bind"].url.render_as_string(hide_password=True)
            print(f"semmap: error: no map {args.map!r} in {where}; maps there: {', '.join(names) or '(none)'} "
                  "(another database? --database-url / SEMMAP_DATABASE_URL)", file=sys.stderr)  # fmt: skip
            return 2
        out = MapQueries().answer(db, row, args.text, args.at, None, None, args.count)
    print(f"understood: {json.dumps(out['parse'])}")
    print(out.get("message", ""))
    for r in out.get("results", [])[: args.count or 5]:
        lm = r["landmark"]
        fp = lm["footprint"]
        line = f"  #{lm['id']} {lm['class']} at ({fp['cx']:.2f}, {fp['cy']:.2f})"
        if r.get("travel_m") is not None:
            line += f": {r['travel_m']:.2f} m by route ({r['straight_line_m']:.2f} m straight)"
        elif r.get("reachable") is False:
            line += f": unreachable ({r.get('reason', '')})"
        if r.get("goal"):
            p, q = r["goal"]["pose"]["position"], r["goal"]["pose"]["orientation"]
            line += f"; goal ({p['x']:.2f}, {p['y']:.2f}) yaw {math.degrees(2 * math.atan2(q['z'], q['w'])):.0f} deg"
        print(line)
    for u in out.get("unreachable", []):
        print(f"  #{u['id']} {u['class']}: unreachable ({u.get('reason', '')})")
    write_json(args.json, out, default=str)
    return 0


def register(sub: Any) -> None:
    qy = sub.add_parser(
        "query",
        help='plain-words query on a stored map: "nearest fire extinguisher" -> landmark, route, Nav2 goal',
        description="Answer a question about a map in the database named by SEMMAP_DATABASE_URL (the service's): "
        "the structured parse, the landmark(s), travel distance on the occupancy grid and straight-line distance, "
        "and a goal pose (PoseStamped-shaped in --json).",
    )
    qy.add_argument("text", help='e.g. "nearest fire extinguisher", "how many doors", "where is the evacuation box"')
    qy.add_argument("--map", required=True, help="map name")
    qy.add_argument("--at", type=types.xy, default=None, metavar="X,Y", help="start, map metres")
    qy.add_argument("--count", type=int, default=None, help="how many results")
    add_json(qy, "the whole answer")
    add_database_url(qy)
    qy.set_defaults(func=cmd_query)
