"""``semmap keys create|list``: API keys, written straight to the service's database."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from app.cli.args import add_database_url


def cmd_keys_create(args: argparse.Namespace) -> int:
    from app.auth import create_key
    from app.cli.database import sessions
    from app.db.models import MapRow

    with sessions(args).begin() as db:
        try:
            if args.map_id is not None and db.get(MapRow, args.map_id) is None:
                raise ValueError(f"--map-id {args.map_id}: no such map in this database")
            row, key = create_key(db, args.name, args.role, args.robot, args.map_id, args.any_map)
        except ValueError as exc:
            print(f"semmap: error: {exc}", file=sys.stderr)
            return 2
        print(f"created {row.role} key {row.id} {row.name!r}; the key (shown only now):")
        print(key)
    return 0


def cmd_keys_list(args: argparse.Namespace) -> int:
    from sqlalchemy import select

    from app.cli.database import sessions
    from app.db.models import ApiKeyRow

    factory = sessions(args)
    with factory() as db:
        rows = list(db.scalars(select(ApiKeyRow).order_by(ApiKeyRow.id)))
        if not rows:
            where = factory.kw["bind"].url.render_as_string(hide_password=True)
            print(f"no API keys in {where}: the service runs without authentication on loopback; "
                  "create one with `semmap keys create --role admin --name NAME`")  # fmt: skip
        for r in rows:
            state = f"revoked {r.revoked_at:%Y-%m-%d}" if r.revoked_at else "active"
            print(f"{r.id:4d}  {r.role:8s}  {r.name:24s}  robot={r.robot_id or '-':10s} map={r.map_id or '-'}  {state}")
    return 0


def register(sub: Any) -> None:
    ks = sub.add_parser("keys", help="API keys (written straight to the database named by SEMMAP_DATABASE_URL)")
    ks_sub = ks.add_subparsers(dest="keys_command", required=True, metavar="ACTION")
    kc = ks_sub.add_parser("create", help="create a key and print it (once)")
    kc.add_argument("--name", required=True)
    kc.add_argument("--role", required=True, choices=["robot", "operator", "admin"])
    kc.add_argument("--robot", default=None, help="robot keys: the robot id it may stream as")
    kc.add_argument(
        "--map-id", type=int, default=None, metavar="N",
        help="limit the key to map N (a robot key streams to this map; it needs --map-id or --any-map)",
    )  # fmt: skip
    kc.add_argument("--any-map", action="store_true", help="a robot key without --map-id: may stream to every map")
    add_database_url(kc)
    kc.set_defaults(func=cmd_keys_create)
    kl = ks_sub.add_parser("list", help="list keys (never the keys themselves)")
    add_database_url(kl)
    kl.set_defaults(func=cmd_keys_list)
