"""The database layer on SQLite and PostgreSQL: migrations, schema checks, registrar state round trip."""

from __future__ import annotations

import pytest
from sqlalchemy import inspect, text

from app.db.core import DatabaseError, current_revision, head_revision, make_engine, prepare, session_factory
from app.db.models import MapRow
from app.db.store import EventWrite, load_map_landmarks, persist_events, registrar_state
from engine import Registrar
from tests.engine.scene import WALL, arc, bin_at, drive


def test_first_start_creates_the_schema(db_url: str) -> None:
    engine = make_engine(db_url)
    assert current_revision(engine) is None
    assert prepare(engine) == head_revision() == "0005"
    tables = set(inspect(engine).get_table_names())
    want = {"maps", "robots", "mapping_sessions", "landmarks", "landmark_history", "api_keys", "landmark_evidence"}
    assert want <= tables
    indexes = {ix["name"] for ix in inspect(engine).get_indexes("landmarks")}
    assert "ix_landmarks_map_id_class_name_state" in indexes and "ix_landmarks_map_id_state_cx_cy" in indexes
    assert prepare(engine) == "0005"  # idempotent
    if engine.dialect.name == "sqlite":
        with engine.connect() as conn:
            assert conn.execute(text("PRAGMA journal_mode")).scalar() == "wal"
    engine.dispose()


def test_unknown_schema_revision_is_refused(db_url: str) -> None:
    engine = make_engine(db_url)
    prepare(engine)
    with engine.begin() as conn:
        conn.execute(text("UPDATE alembic_version SET version_num = '9999'"))
    with pytest.raises(DatabaseError, match="revision '9999', which this semmap does not know"):
        prepare(engine)
    engine.dispose()


def test_no_migrate_refuses_an_old_schema(tmp_path: object) -> None:
    engine = make_engine(f"sqlite:///{tmp_path}/old.db")
    with pytest.raises(DatabaseError, match="run `alembic upgrade head`"):
        prepare(engine, upgrade=False)


def test_landmarks_round_trip_through_the_database(db_url: str) -> None:
    engine = make_engine(db_url)
    prepare(engine)
    sessions = session_factory(engine)
    reg = Registrar()
    world = [WALL, bin_at(3.0, -0.6, 1), bin_at(3.0, 0.6, 2)]
    drive(reg, world, arc(8))
    reg.relabel(2, "bench")
    with sessions.begin() as db:
        m = MapRow(name="floor")
        db.add(m)
        db.flush()
        map_id = m.id
        writes = [
            EventWrite("created", lm, "confirmed", lm.first_seen_ns, reg.landmark_record(lm.id))
            for lm in reg.landmarks()
        ]
        persist_events(db, map_id, None, writes)
    with sessions() as db:
        rows = load_map_landmarks(db, map_id)
        assert [r.class_name for r in rows] == ["rubbish_bin", "bench"]
        assert [len(r.history) for r in rows] == [1, 1]
        restored = Registrar.from_state(registrar_state(rows))
    for a, b in zip(reg.landmarks(), restored.landmarks(), strict=True):
        assert (a.id, a.class_name, a.detected_class) == (b.id, b.class_name, b.detected_class)
        assert a.footprint.cx == pytest.approx(b.footprint.cx, abs=1e-4)
        assert a.footprint.length == pytest.approx(b.footprint.length, abs=1e-3)
    # The restored registrar continues: nothing registered twice.
    drive(restored, world, arc(8), start_ns=10**9)
    assert [lm.id for lm in restored.landmarks()] == [1, 2]
    engine.dispose()


def test_the_migration_matches_the_models(db_url: str) -> None:
    from alembic.autogenerate import compare_metadata
    from alembic.runtime.migration import MigrationContext

    from app.db.models import Base

    engine = make_engine(db_url)
    prepare(engine)
    with engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn), Base.metadata)
    assert diff == [], f"models and migrations disagree: {diff}"
    engine.dispose()
