"""Map leases: exactly one server replica owns a map's engine at a time (several ``semmap serve`` on one
PostgreSQL database).

A lease is a row of ``map_leases`` (map, owner, the owner's advertised URL, a fencing token and an expiry on
the database's clock). A replica takes a map's lease when the map has none or its lease has expired; the
token then grows by one. The owner moves the expiry forward from a heartbeat thread and, in the same
statement, in every transaction that writes the map (:meth:`Leases.fence`): that statement matches only
while owner and token are still its own, and it row-locks the lease until the write commits, so a takeover
waits for a write in progress and a replica that lost its lease (paused past its expiry, cut off from the
database) can never write again. Why a lease row rather than an advisory lock: docs/decisions.md.

SQLite serves one process (the second server on a file is refused, :class:`SqliteLock`), so there
leases are off and every map is this process's.
"""

from __future__ import annotations

import fcntl
import logging
import os
import threading
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, text
from sqlalchemy.exc import IntegrityError, OperationalError
from sqlalchemy.orm import Session

from app.db.core import DatabaseError

log = logging.getLogger("semmap.leases")

_NOW = "extract(epoch from clock_timestamp())"


class NotOwner(LookupError):
    """Another live replica owns the map: ``url`` is where it serves."""

    def __init__(self, map_id: int, owner: str, url: str) -> None:
        super().__init__(f"map {map_id} is served by replica {owner} at {url}")
        self.map_id, self.owner, self.url = map_id, owner, url


@dataclass(frozen=True)
class Lease:
    """A lease this replica took: the map and the fencing token it took it with."""

    map_id: int
    token: int


class LeaseLost(RuntimeError):
    """This replica's lease on a map was taken over (or the map deleted): it must not write the map."""

    def __init__(self, lease: Lease) -> None:
        super().__init__(f"this server no longer owns map {lease.map_id} (its lease was taken over or the map deleted)")
        self.lease = lease
        self.map_id = lease.map_id


class MapMissing(LookupError):
    """The map of a lease to take is not in the database."""


class Leases:
    """This replica's map leases (``enabled`` on PostgreSQL only; otherwise every map is owned here)."""

    def __init__(
        self, engine: Engine, url: str, ttl_s: float, on_lost: Callable[[Lease], None], replica_id: str | None = None
    ) -> None:
        self.engine = engine
        self.url = url
        self.ttl_s = ttl_s
        self.on_lost = on_lost
        self.replica_id = replica_id or f"{os.uname().nodename[:24]}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self.enabled = engine.dialect.name == "postgresql"
        self._held: dict[int, Lease] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if self.enabled:
            self._sweep_own_url()
            self._thread = threading.Thread(target=self._heartbeat, name="semmap-leases", daemon=True)
            self._thread.start()

    # ------------------------------------------------------------------ taking and giving back
    def _sweep_own_url(self) -> None:
        """Leases left by an earlier process on this machine at this replica's own address are free: that
        process is gone, since this one now serves there (a restart need not wait for them to expire)."""
        host = self.replica_id.rsplit("-", 2)[0]
        with self.engine.begin() as c:
            n = c.execute(
                text(
                    "UPDATE map_leases SET expires_at = 0 "
                    "WHERE url = :u AND left(owner, length(:h)) = :h AND owner <> :o"
                ),
                {"u": self.url, "h": host + "-", "o": self.replica_id},
            ).rowcount
        if n:
            log.info("%d map lease(s) of an earlier server at %s released", n, self.url)

    def acquire(self, map_id: int) -> Lease:
        """This replica's lease on the map: held already, taken now (free or expired), or NotOwner naming
        the live owner. MapMissing when the map is not in the database."""
        with self._lock:
            held = self._held.get(map_id)
        if held is not None or not self.enabled:
            return held or Lease(map_id, 0)
        for _ in range(3):
            try:
                lease = self._take(map_id)
            except IntegrityError as exc:  # a replica inserted the row first, or the map is gone
                if "map_leases_map_id_maps" in str(exc.orig):
                    raise MapMissing(map_id) from None
                continue
            except OperationalError as exc:
                if getattr(exc.orig, "sqlstate", None) != "55P03":  # lock_not_available: lock_timeout ran out
                    raise
                raise NotOwner(map_id, "(busy)", self._url_of(map_id) or self.url) from None
            with self._lock:
                self._held[map_id] = lease
            log.info("map %d: lease taken by %s (token %d)", map_id, self.replica_id, lease.token)
            return lease
        raise RuntimeError(f"map {map_id}: could not take its lease (contended)")

    def _take(self, map_id: int) -> Lease:
        p = {"m": map_id, "o": self.replica_id, "u": self.url, "ttl": self.ttl_s}
        with self.engine.connect() as c:  # unlocked first: a live owner is the common case, and it may be mid-write
            live = c.execute(
                text(f"SELECT owner, url FROM map_leases WHERE map_id = :m AND expires_at > {_NOW}"), p
            ).first()
        if live is not None and live.owner != self.replica_id:
            raise NotOwner(map_id, live.owner, live.url)
        with self.engine.begin() as c:
            # An owner mid-write holds the row; wait for it a little only (a paused owner's transaction is ended
            # by the server after idle_in_transaction_session_timeout, see app.db.core.make_engine).
            c.execute(text("SET LOCAL lock_timeout = '2s'"))
            row = c.execute(
                text(
                    f"SELECT owner, url, token, expires_at > {_NOW} AS live FROM map_leases "
                    "WHERE map_id = :m FOR UPDATE"
                ),
                p,
            ).first()
            if row is None:
                c.execute(
                    text(
                        "INSERT INTO map_leases (map_id, owner, url, token, expires_at) "
                        f"VALUES (:m, :o, :u, 1, {_NOW} + :ttl)"
                    ),
                    p,
                )
                return Lease(map_id, 1)
            if row.live and row.owner != self.replica_id:
                raise NotOwner(map_id, row.owner, row.url)
            token = c.execute(
                text(
                    f"UPDATE map_leases SET owner = :o, url = :u, token = token + 1, expires_at = {_NOW} + :ttl "
                    "WHERE map_id = :m RETURNING token"
                ),
                p,
            ).scalar_one()
            return Lease(map_id, int(token))

    def _url_of(self, map_id: int) -> str | None:
        with self.engine.connect() as c:
            url = c.execute(text("SELECT url FROM map_leases WHERE map_id = :m"), {"m": map_id}).scalar()
        return None if url is None else str(url)

    def still_held(self, lease: Lease) -> bool:
        """Whether ``lease`` is still this replica's in the database (after a write failed: a write cut off by a
        takeover, e.g. its transaction ended by the server while this replica was paused, is no data error)."""
        if not self.enabled:
            return True
        with self.engine.connect() as c:
            row = c.execute(
                text("SELECT 1 FROM map_leases WHERE map_id = :m AND owner = :o AND token = :t"),
                {"m": lease.map_id, "o": self.replica_id, "t": lease.token},
            ).first()
        return row is not None

    def other_owner(self, map_id: int) -> tuple[str, str] | None:
        """(replica id, URL) of the live replica that owns the map, if another one does."""
        if not self.enabled or map_id in self._held:
            return None
        with self.engine.connect() as c:
            row = c.execute(
                text(f"SELECT owner, url FROM map_leases WHERE map_id = :m AND expires_at > {_NOW}"), {"m": map_id}
            ).first()
        return None if row is None or row.owner == self.replica_id else (str(row.owner), str(row.url))

    def fence(self, db: Session, lease: Lease) -> None:
        """In a transaction that writes the map: renew ``lease`` if it is still this replica's, with the same
        token (row-locking it until the commit), else raise LeaseLost and write nothing."""
        if not self.enabled:
            return
        with self._lock:
            current = self._held.get(lease.map_id)
        if current != lease or not self._renew(db, lease):
            raise LeaseLost(lease)

    def _renew(self, conn: Session | object, lease: Lease) -> bool:
        p = {"m": lease.map_id, "o": self.replica_id, "t": lease.token, "ttl": self.ttl_s}
        sql = text(f"UPDATE map_leases SET expires_at = {_NOW} + :ttl WHERE map_id = :m AND owner = :o AND token = :t")
        return bool(conn.execute(sql, p).rowcount)  # type: ignore[attr-defined]

    def drop(self, map_id: int, lease: Lease | None = None) -> None:
        """Forget the map's lease (``lease`` only: not a newer one taken since) when lost or its map deleted;
        nothing is written."""
        with self._lock:
            if lease is None or self._held.get(map_id) == lease:
                self._held.pop(map_id, None)

    def release(self, map_id: int) -> None:
        """Give the lease back (the map is free for any replica at once)."""
        with self._lock:
            lease = self._held.pop(map_id, None)
        if lease is None or not self.enabled:
            return
        with self.engine.begin() as c:
            c.execute(
                text("UPDATE map_leases SET expires_at = 0 WHERE map_id = :m AND owner = :o AND token = :t"),
                {"m": map_id, "o": self.replica_id, "t": lease.token},
            )

    def held(self) -> list[int]:
        with self._lock:
            return list(self._held)

    # ------------------------------------------------------------------ heartbeat
    def _heartbeat(self) -> None:
        while not self._stop.wait(self.ttl_s / 3):
            for map_id in self.held():
                with self._lock:
                    lease = self._held.get(map_id)
                if lease is None:
                    continue
                try:
                    with self.engine.begin() as c:
                        ok = self._renew(c, lease)
                except Exception:
                    log.exception("map %d: lease renewal failed (tried again in %.1f s)", map_id, self.ttl_s / 3)
                    continue
                if not ok:
                    log.warning("map %d: lease lost (another replica took it over)", map_id)
                    self.drop(map_id, lease)
                    try:
                        self.on_lost(lease)
                    except Exception:
                        log.exception("map %d: handling the lost lease failed", map_id)

    def close(self) -> None:
        """Stop the heartbeat and give every lease back."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        for map_id in self.held():
            try:
                self.release(map_id)
            except Exception:
                log.exception("map %d: could not give its lease back", map_id)


_sqlite_held: dict[Path, list[Any]] = {}
"""Lock files this process holds, with how many services use each (services in one process share the file)."""
_sqlite_guard = threading.Lock()


class SqliteLock:
    """An exclusive lock beside a SQLite database, held while this process serves it, so that a second
    server process on the same file refuses to start (DatabaseError saying why); it goes with the process."""

    def __init__(self, path: Path) -> None:
        self.path = path.resolve().with_name(path.name + ".server.lock")
        with _sqlite_guard:
            held = _sqlite_held.get(self.path)
            if held is not None:
                held[1] += 1
                return
            self.path.parent.mkdir(parents=True, exist_ok=True)
            f = open(self.path, "a+")  # noqa: SIM115 - held open on purpose: the lock lives as long as the file
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                f.seek(0)
                who = f.read().strip() or "another process"
                f.close()
                raise DatabaseError(
                    f"the SQLite database {path} is in use by another semmap server ({who}): SQLite serves one "
                    "server process. Stop the other server, give this one another SEMMAP_DATABASE_URL, or run "
                    "several servers on PostgreSQL (docs/deployment.md)"
                ) from None
            f.seek(0)
            f.truncate()
            f.write(f"pid {os.getpid()} on {os.uname().nodename}\n")
            f.flush()
            _sqlite_held[self.path] = [f, 1]

    def close(self) -> None:
        with _sqlite_guard:
            held = _sqlite_held.get(self.path)
            if held is None:
                return
            held[1] -= 1
            if held[1] == 0:
                del _sqlite_held[self.path]
                held[0].close()
