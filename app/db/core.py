"""Connecting to the database and keeping its schema at the code's Alembic head."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine, create_engine, event, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import ArgumentError, OperationalError
from sqlalchemy.orm import Session, sessionmaker

log = logging.getLogger("semmap.db")
MIGRATIONS = Path(__file__).resolve().parents[2] / "migrations"


class DatabaseError(RuntimeError):
    """The database cannot be used (unreachable, or its schema does not match this code)."""


def _sqlite_pragmas(dbapi_conn: Any, _record: Any) -> None:
    cur = dbapi_conn.cursor()
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute("PRAGMA synchronous=NORMAL")
    cur.execute("PRAGMA foreign_keys=ON")
    cur.execute("PRAGMA busy_timeout=10000")
    cur.close()


def make_engine(url: str, idle_transaction_s: float | None = None) -> Engine:
    """An engine for ``url``; SQLite files get WAL mode, foreign keys and a busy timeout. On PostgreSQL,
    ``idle_transaction_s`` has the server end a session whose transaction idles that long (a paused replica's
    open write must not hold a map's lease row for ever: :mod:`app.leases`)."""
    try:
        parsed = make_url(url)
    except ArgumentError as exc:
        raise DatabaseError(f"SEMMAP_DATABASE_URL {url!r} is not a database URL: {exc}") from exc
    if parsed.get_backend_name() == "sqlite":
        db = parsed.database
        if db and db != ":memory:":
            Path(db).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 10})
        event.listen(engine, "connect", _sqlite_pragmas)
        return engine
    connect_args: dict[str, Any] = {}
    if idle_transaction_s and parsed.get_backend_name() == "postgresql":
        connect_args["options"] = f"-c idle_in_transaction_session_timeout={int(idle_transaction_s * 1000)}"
    return create_engine(url, pool_pre_ping=True, pool_size=10, max_overflow=10, connect_args=connect_args)


def alembic_config(url: str) -> Config:
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    cfg.attributes["url"] = url
    return cfg


def head_revision() -> str:
    head = ScriptDirectory.from_config(alembic_config("")).get_current_head()
    assert head is not None
    return head


def current_revision(engine: Engine) -> str | None:
    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def check_ready(engine: Engine, schema: str) -> tuple[bool, str]:
    """Whether the database answers and holds schema revision ``schema``, and the revision it holds ("" when
    it cannot be read). Any failure to reach it means not ready, never an error."""
    revision = ""
    try:
        with engine.connect() as conn:
            conn.execute(text("SELECT 1"))
        revision = current_revision(engine) or ""
    except Exception:
        return False, revision
    return revision == schema, revision


def prepare(engine: Engine, upgrade: bool = True) -> str:
    """Bring the schema to this code's head (``upgrade``) or check that it is there.

    Refuses, with a message saying what to do, a database from a newer semmap (a revision this code
    does not know) or, with ``upgrade=False``, one that is behind.
    """
    url = engine.url.render_as_string(hide_password=False)
    script = ScriptDirectory.from_config(alembic_config(url))
    head = script.get_current_head()
    try:
        current = current_revision(engine)
    except OperationalError as exc:
        raise DatabaseError(f"cannot connect to {engine.url.render_as_string()}: {exc.orig}") from exc
    if current == head:
        return str(head)
    known = {rev.revision for rev in script.walk_revisions()}
    if current is not None and current not in known:
        raise DatabaseError(
            f"database {engine.url.render_as_string()} is at schema revision {current!r}, which this semmap "
            f"does not know (its head is {head!r}): it was written by a newer semmap; upgrade semmap or "
            "point SEMMAP_DATABASE_URL at another database"
        )
    if not upgrade:
        raise DatabaseError(
            f"database schema is at {current!r}, this code needs {head!r}: run `alembic upgrade head` "
            "(or start the service without --no-migrate)"
        )
    cfg = alembic_config(url)
    with engine.begin() as conn:
        if engine.dialect.name == "postgresql":
            # Replicas starting together: one migrates, the others wait here and find the schema done.
            conn.execute(text("SELECT pg_advisory_xact_lock(7361001)"))
            current = MigrationContext.configure(conn).get_current_revision()
            if current == head:
                return str(head)
        log.info("migrating database %s from %s to %s", engine.url.render_as_string(), current, head)
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, "head")
    return str(head)


def session_factory(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(engine, expire_on_commit=False)
