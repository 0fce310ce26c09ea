"""API keys with roles: ``robot`` (stream as its own robot id, to its map), ``operator`` (read, query,
correct), ``admin`` (everything, including maps, robots and keys).

Keys are random strings shown once; only their SHA-256 is stored. A request carries one as
``Authorization: Bearer KEY``, ``X-API-Key: KEY`` or, where headers cannot be set (browser
websockets), ``?api_key=KEY``. With no keys in the database and the service bound to loopback, every
request is treated as admin: local development mode, announced in the start-up log.
"""

from __future__ import annotations

import hashlib
import ipaddress
import secrets
import time
from dataclasses import dataclass

from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from app.db.models import ApiKeyRow, utcnow

ROLES = ("robot", "operator", "admin")


@dataclass(frozen=True)
class Principal:
    role: str
    name: str
    robot_id: str | None = None
    map_id: int | None = None

    def can(self, role: str) -> bool:
        if self.role == "admin":
            return True
        return self.role == role or (role == "read" and self.role == "operator")


DEV = Principal("admin", "local-development")


def hash_key(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


def is_loopback(host: str) -> bool:
    if host in ("localhost",):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def create_key(
    db: Session, name: str, role: str, robot_id: str | None = None, map_id: int | None = None
) -> tuple[ApiKeyRow, str]:
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")
    if role == "robot" and not robot_id:
        raise ValueError("a robot key needs the robot id it may stream as")
    key = "smk_" + secrets.token_urlsafe(24)
    row = ApiKeyRow(name=name, key_hash=hash_key(key), role=role, robot_id=robot_id, map_id=map_id)
    db.add(row)
    db.flush()
    return row, key


class Keys:
    """Looks keys up (cached briefly: key checks are on every request)."""

    def __init__(self, sessions: sessionmaker[Session], host: str) -> None:
        self.sessions = sessions
        self.loopback = is_loopback(host)
        self._count_at = -1e9
        self._count = 0
        self._cache: dict[str, tuple[float, Principal | None]] = {}

    def count(self) -> int:
        now = time.monotonic()
        if now - self._count_at > 2.0:
            with self.sessions() as db:
                self._count = int(
                    db.scalar(select(func.count()).select_from(ApiKeyRow).where(ApiKeyRow.revoked_at.is_(None))) or 0
                )
            self._count_at = now
        return self._count

    @property
    def dev_mode(self) -> bool:
        return self.loopback and self.count() == 0

    def invalidate(self) -> None:
        self._count_at = -1e9
        self._cache.clear()

    def principal(self, key: str | None) -> Principal | None:
        """The key's principal; None for a missing, unknown or revoked key (DEV in development mode)."""
        if self.dev_mode:
            return DEV
        if not key:
            return None
        if len(key) > 200:
            return None
        now = time.monotonic()
        digest = hash_key(key)
        hit = self._cache.get(digest)
        if hit is not None and now - hit[0] < 5.0:
            return hit[1]
        with self.sessions() as db:
            row = db.scalars(select(ApiKeyRow).where(ApiKeyRow.key_hash == digest)).first()
        if row is None or row.revoked_at is not None:
            return None  # misses are not cached: junk keys must not grow memory
        p = Principal(row.role, row.name, row.robot_id, row.map_id)
        if len(self._cache) >= 1024:
            self._cache.clear()
        self._cache[digest] = (now, p)
        return p


def revoke(db: Session, key_id: int) -> bool:
    row = db.get(ApiKeyRow, key_id)
    if row is None:
        return False
    row.revoked_at = utcnow()
    return True
