"""The landmark database: tables and indexes (SQLAlchemy 2; migrations in ``migrations/``).

Units: metres and radians in the map frame; ``*_ns`` are ROS stamps (nanoseconds since the epoch);
``*_at`` are server wall-clock times (UTC). Fused points are float32 (N, 3) little-endian blobs.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any, ClassVar

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    UniqueConstraint,
    false,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship

from engine.footprint import Footprint

NAMING = {
    "ix": "ix_%(table_name)s_%(column_0_N_name)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> datetime:
    return datetime.now(UTC)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING)
    type_annotation_map: ClassVar[dict[Any, Any]] = {dict[str, Any]: JSON, datetime: DateTime(timezone=True)}


class MapRow(Base):
    """One floor of a building: its occupancy grid as map_server files (YAML fields + image)."""

    __tablename__ = "maps"
    __table_args__ = ({"sqlite_autoincrement": True},)  # ids are never reused (keys and clients use them)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(120), unique=True)
    description: Mapped[str] = mapped_column(Text, default="")
    frame_id: Mapped[str] = mapped_column(String(64), default="map")
    resolution: Mapped[float | None] = mapped_column(Float, nullable=True)
    origin_x: Mapped[float] = mapped_column(Float, default=0.0)
    origin_y: Mapped[float] = mapped_column(Float, default=0.0)
    origin_yaw: Mapped[float] = mapped_column(Float, default=0.0)
    width: Mapped[int] = mapped_column(Integer, default=0)
    height: Mapped[int] = mapped_column(Integer, default=0)
    occupied_thresh: Mapped[float] = mapped_column(Float, default=0.65)
    free_thresh: Mapped[float] = mapped_column(Float, default=0.196)
    cells: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)
    """int8 (height, width) row 0 = bottom (ROS OccupancyGrid order): -1 unknown, 0..100."""
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)


class RobotRow(Base):
    __tablename__ = "robots"
    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    name: Mapped[str] = mapped_column(String(120), default="")
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    last_seen_at: Mapped[datetime | None] = mapped_column(nullable=True)


class SessionRow(Base):
    """One robot mapping one map; reconnects continue it (sequence numbers carry on)."""

    __tablename__ = "mapping_sessions"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    robot_id: Mapped[str] = mapped_column(ForeignKey("robots.id", ondelete="CASCADE"))
    map_id: Mapped[int] = mapped_column(ForeignKey("maps.id", ondelete="CASCADE"))
    started_at: Mapped[datetime] = mapped_column(default=utcnow)
    ended_at: Mapped[datetime | None] = mapped_column(nullable=True)
    last_seq: Mapped[int] = mapped_column(BigInteger, default=-1)
    protocol_version: Mapped[int] = mapped_column(Integer, default=1)
    hello: Mapped[dict[str, Any]] = mapped_column(default=dict)
    frames_received: Mapped[int] = mapped_column(BigInteger, default=0)
    frames_processed: Mapped[int] = mapped_column(BigInteger, default=0)
    frames_dropped: Mapped[int] = mapped_column(BigInteger, default=0)
    frames_rejected: Mapped[int] = mapped_column(BigInteger, default=0)
    detections: Mapped[int] = mapped_column(BigInteger, default=0)
    landmarks_created: Mapped[int] = mapped_column(Integer, default=0)
    __table_args__ = (Index(None, "robot_id", "map_id", "ended_at"), {"sqlite_autoincrement": True})


class LandmarkRow(Base):
    """A registered object. ``engine_id`` is the registrar's id within the map; ``id`` is global."""

    __tablename__ = "landmarks"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    map_id: Mapped[int] = mapped_column(ForeignKey("maps.id", ondelete="CASCADE"))
    engine_id: Mapped[int] = mapped_column(Integer)
    class_name: Mapped[str] = mapped_column(String(40))
    """What it is on the map: the operator's label where one was given, else the detector's class."""
    detected_class: Mapped[str] = mapped_column(String(40))
    state: Mapped[str] = mapped_column(String(16), default="confirmed")
    """confirmed | retired | deleted"""
    verified: Mapped[bool] = mapped_column(Boolean, default=False)
    drawn: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    """The box (cx .. z_max) is the one an operator drew, and stays so: the registrar does not refit it."""
    cx: Mapped[float] = mapped_column(Float)
    cy: Mapped[float] = mapped_column(Float)
    length: Mapped[float] = mapped_column(Float)
    width: Mapped[float] = mapped_column(Float)
    yaw: Mapped[float] = mapped_column(Float)
    z_min: Mapped[float] = mapped_column(Float)
    z_max: Mapped[float] = mapped_column(Float)
    confidence: Mapped[float] = mapped_column(Float)
    mean_score: Mapped[float] = mapped_column(Float, default=0.0)
    n_observations: Mapped[int] = mapped_column(Integer, default=0)
    n_missed: Mapped[int] = mapped_column(Integer, default=0)
    first_seen_ns: Mapped[int] = mapped_column(BigInteger)
    last_seen_ns: Mapped[int] = mapped_column(BigInteger)
    notes: Mapped[str] = mapped_column(Text, default="")
    session_id: Mapped[int | None] = mapped_column(
        ForeignKey("mapping_sessions.id", ondelete="SET NULL"), nullable=True
    )
    # Registrar state, so a restarted service continues instead of registering objects again.
    points: Mapped[bytes] = mapped_column(LargeBinary)
    weights: Mapped[bytes] = mapped_column(LargeBinary)
    logodds: Mapped[float] = mapped_column(Float)
    score_sum: Mapped[float] = mapped_column(Float, default=0.0)
    view_x: Mapped[float] = mapped_column(Float, default=0.0)
    view_y: Mapped[float] = mapped_column(Float, default=0.0)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)
    history: Mapped[list[HistoryRow]] = relationship(
        back_populates="landmark", cascade="all, delete-orphan", order_by="HistoryRow.id", passive_deletes=True
    )
    __table_args__ = (
        UniqueConstraint("map_id", "engine_id"),
        Index(None, "map_id", "class_name", "state"),
        Index(None, "map_id", "state", "cx", "cy"),
        Index(None, "map_id", "last_seen_ns"),
        {"sqlite_autoincrement": True},
    )

    @property
    def footprint(self) -> Footprint:
        """The stored rectangle as the engine's :class:`Footprint` (metres, radians, map frame)."""
        return Footprint(self.cx, self.cy, self.length, self.width, self.yaw)


class HistoryRow(Base):
    """What changed on a landmark, when, by whom (the engine in a session, or an operator)."""

    __tablename__ = "landmark_history"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    landmark_id: Mapped[int] = mapped_column(ForeignKey("landmarks.id", ondelete="CASCADE"))
    session_id: Mapped[int | None] = mapped_column(
        ForeignKey("mapping_sessions.id", ondelete="SET NULL"), nullable=True
    )
    at: Mapped[datetime] = mapped_column(default=utcnow)
    stamp_ns: Mapped[int] = mapped_column(BigInteger, default=0)
    kind: Mapped[str] = mapped_column(String(24))
    """created | updated | retired | relabelled | verified | deleted | merged | split | notes"""
    actor: Mapped[str] = mapped_column(String(120), default="engine")
    detail: Mapped[dict[str, Any]] = mapped_column(default=dict)
    landmark: Mapped[LandmarkRow] = relationship(back_populates="history")
    __table_args__ = (Index(None, "landmark_id", "id"),)


class EvidenceRow(Base):
    """A camera crop of one of a landmark's best observations: the frame region around the instance's mask,
    the mask's outline drawn, as a JPEG (longest side at most ``app.evidence.MAX_SIDE`` px). A landmark keeps
    at most ``app.evidence.KEEP`` of them, the best by ``weight``; they go with the landmark."""

    __tablename__ = "landmark_evidence"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    landmark_id: Mapped[int] = mapped_column(ForeignKey("landmarks.id", ondelete="CASCADE"))
    stamp_ns: Mapped[int] = mapped_column(BigInteger)
    robot_id: Mapped[str] = mapped_column(String(64), default="")
    score: Mapped[float] = mapped_column(Float)
    """The detection's score."""
    weight: Mapped[float] = mapped_column(Float)
    """The observation's quality weight (score decayed with distance and off-axis angle): what ranks crops."""
    width: Mapped[int] = mapped_column(Integer)
    height: Mapped[int] = mapped_column(Integer)
    jpeg: Mapped[bytes] = mapped_column(LargeBinary)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    __table_args__ = (Index(None, "landmark_id", "weight"), {"sqlite_autoincrement": True})


class ApiKeyRow(Base):
    """An API key (only its SHA-256 is stored). ``robot`` keys are bound to a robot id and a map."""

    __tablename__ = "api_keys"
    __table_args__ = ({"sqlite_autoincrement": True},)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(120))
    key_hash: Mapped[str] = mapped_column(String(64), unique=True)
    role: Mapped[str] = mapped_column(String(16))
    robot_id: Mapped[str | None] = mapped_column(String(64), nullable=True)
    map_id: Mapped[int | None] = mapped_column(ForeignKey("maps.id", ondelete="CASCADE"), nullable=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    revoked_at: Mapped[datetime | None] = mapped_column(nullable=True)


class ServiceStateRow(Base):
    """Facts about the service kept apart from the rows they are about, e.g. ``keys_existed``: an API key
    was created on this database (it outlives every key row, so deleting the maps that scoped keys never
    brings local development mode back)."""

    __tablename__ = "service_state"
    name: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[str] = mapped_column(Text, default="")
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)


class MapLeaseRow(Base):
    """Which replica owns a map's engine (PostgreSQL deployments with several servers; :mod:`app.leases`).
    ``token`` grows by one at every change of owner: the owner checks it in every write, so a replica that
    lost the lease can never write. ``expires_at`` is the database's clock (seconds since the epoch); the
    owner moves it forward while it lives."""

    __tablename__ = "map_leases"
    map_id: Mapped[int] = mapped_column(ForeignKey("maps.id", ondelete="CASCADE"), primary_key=True)
    owner: Mapped[str] = mapped_column(String(64))
    url: Mapped[str] = mapped_column(String(512))
    token: Mapped[int] = mapped_column(BigInteger)
    expires_at: Mapped[float] = mapped_column(Float)
