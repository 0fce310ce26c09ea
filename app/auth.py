"""API keys with roles: ``robot`` (stream as its own robot id, to its map; to any map only when created
so), ``operator`` (read, query,
correct), ``admin`` (everything, including maps, robots and keys).

Keys are random strings shown once; only their SHA-256 is stored. A request carries one as
``Authorization: Bearer KEY``, ``X-API-Key: KEY`` or, where headers cannot be set (browser
websockets), ``?api_key=KEY``. With no keys in the database and the service bound to loopback, every
request is treated as admin: local development mode, announced in the log.

Once a database has held a key (active, revoked, or gone with the map it was limited to: the
``service_state`` table keeps that fact), revoking the last one does not bring local
development mode back: the service refuses every request until an operator creates a key with
``semmap keys create`` on the database, or starts the service with ``SEMMAP_ALLOW_DEV_MODE=1``
(``semmap serve --allow-dev-mode``). Every change of mode is logged as a warning.
"""

from __future__ import annotations

import hashlib
import ipaddress
import logging
import secrets
import threading
import time
from dataclasses import dataclass

from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from app.db.models import ApiKeyRow, ServiceStateRow, utcnow

ROLES = ("robot", "operator", "admin")

log = logging.getLogger("semmap.auth")

DEVELOPMENT, KEYS, LOCKED = "development", "keys", "locked"
"""Authentication modes: every request is admin; a key is needed; no active key (every request refused)."""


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

KEYS_EXISTED = "keys_existed"
"""The ``service_state`` row that says an API key was created on this database. It outlives every key row
(map-scoped keys go with their map), so a restarted service never falls back to development mode."""


def note_keys_existed(db: Session) -> None:
    """Record (once) that this database has had an API key; the caller commits."""
    if db.get(ServiceStateRow, KEYS_EXISTED) is not None:
        return
    try:
        with db.begin_nested():
            db.add(ServiceStateRow(name=KEYS_EXISTED, value="1"))
    except IntegrityError:
        pass  # a concurrent first key wrote it


def keys_existed(db: Session) -> bool:
    """Whether this database has ever held an API key (active, revoked or gone with its map)."""
    if db.get(ServiceStateRow, KEYS_EXISTED) is not None:
        return True
    return bool(db.scalar(select(func.count()).select_from(ApiKeyRow)))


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
    db: Session,
    name: str,
    role: str,
    robot_id: str | None = None,
    map_id: int | None = None,
    any_map: bool = False,
) -> tuple[ApiKeyRow, str]:
    """A new key (the row, and the key itself to show once). A robot key names the robot it streams as
    and the map it streams to; ``any_map`` instead lets it stream to every map, said explicitly. (Robot
    keys made before this rule, with no map, keep streaming to any map.)"""
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")
    if role == "robot" and not robot_id:
        raise ValueError("a robot key needs the robot id it may stream as")
    if any_map and map_id is not None:
        raise ValueError(f"a key is limited to map {map_id} or to no map (any map), not both")
    if role == "robot" and map_id is None and not any_map:
        raise ValueError(
            "a robot key needs the map it streams to (--map-id N; REST: map_id), or --any-map "
            '(REST: "any_map": true) to let it stream to every map'
        )
    key = "smk_" + secrets.token_urlsafe(24)
    row = ApiKeyRow(name=name, key_hash=hash_key(key), role=role, robot_id=robot_id, map_id=map_id)
    db.add(row)
    db.flush()
    note_keys_existed(db)
    return row, key


class Keys:
    """Looks keys up (cached briefly: key checks are on every request) and decides the authentication mode."""

    def __init__(self, sessions: sessionmaker[Session], host: str, allow_dev_mode: bool = False) -> None:
        self.sessions = sessions
        self.host = host
        self.loopback = is_loopback(host)
        self.allow_dev_mode = allow_dev_mode
        self._lock = threading.Lock()
        self._count_at = -1e9
        self._count = 0
        self._existed = False
        """Whether the database has held a key (it never becomes False again in this process)."""
        self._mode: str | None = None
        self._cache: dict[str, tuple[float, Principal | None]] = {}

    def _refresh(self, force: bool = False) -> None:
        with self._lock:
            now = time.monotonic()
            if not force and now - self._count_at <= 2.0:
                return
            with self.sessions() as db:
                active = db.scalar(select(func.count()).select_from(ApiKeyRow).where(ApiKeyRow.revoked_at.is_(None)))
                existed = self._existed or keys_existed(db)
            self._count = int(active or 0)
            self._existed = existed
            self._count_at = now
            self._note_mode()

    def _note_mode(self) -> None:
        mode = self._decide()
        if mode == self._mode:
            return
        was, self._mode = self._mode, mode
        change = f"authentication mode {was} -> {mode}" if was else f"authentication mode {mode}"
        if mode == DEVELOPMENT:
            why = (
                "API keys existed but none is active, and SEMMAP_ALLOW_DEV_MODE is set"
                if self._existed
                else "no API keys configured"
            )
            log.warning(
                "%s: LOCAL DEVELOPMENT MODE: %s; every request on %s is treated as admin. Create keys with "
                "`semmap keys create` before exposing this service.",
                change,
                why,
                self.host,
            )
        elif mode == LOCKED:
            log.warning(
                "%s: no active API key: every request is refused until one is created with `semmap keys create "
                "--role admin --name NAME` on this database%s",
                change,
                " (or the service is restarted with SEMMAP_ALLOW_DEV_MODE=1)" if self.loopback else "",
            )
        else:
            log.warning("%s: %d active API key(s); every request needs one", change, self._count)

    def _decide(self) -> str:
        if self._count > 0:
            return KEYS
        if self.loopback and (not self._existed or self.allow_dev_mode):
            return DEVELOPMENT
        return LOCKED

    def count(self) -> int:
        """Active (not revoked) keys."""
        self._refresh()
        return self._count

    @property
    def mode(self) -> str:
        """DEVELOPMENT, KEYS or LOCKED."""
        self._refresh()
        with self._lock:
            return self._decide()

    @property
    def dev_mode(self) -> bool:
        return self.mode == DEVELOPMENT

    def invalidate(self) -> None:
        """Keys changed: forget cached lookups and re-read the keys now (logging a change of mode)."""
        self._cache.clear()
        self._refresh(force=True)

    def principal(self, key: str | None) -> Principal | None:
        """The key's principal; None for a missing, unknown or revoked key (DEV in development mode)."""
        if self.dev_mode:
            return DEV
        if not key:
            return None
        if len(key) > 200:
            return None
        return self.principal_for_hash(hash_key(key))

    def principal_for_hash(self, digest: str) -> Principal | None:
        """:meth:`principal` for a key known by its hash (a token handed out for it)."""
        if self.dev_mode:
            return DEV
        now = time.monotonic()
        hit = self._cache.get(digest)
        if hit is not None and now - hit[0] < 5.0:
            return hit[1]
        with self.sessions() as db:
            row = db.scalars(select(ApiKeyRow).where(ApiKeyRow.key_hash == digest)).first()
        if row is None or row.revoked_at is not None:
            return None  # misses are not cached: junk keys must not grow memory
        p = Principal(row.role, row.name, row.robot_id, row.map_id)
        if self._mode == LOCKED:  # a key made on the database while locked: the mode changes now, and is logged now
            self._refresh(force=True)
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
