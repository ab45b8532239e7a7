"""The durable intervention log: an append-only, hash-chained SQLite table.

Why this shape (see FIELD-NOTES, "Durable logs" and 21 CFR Part 11):

* WAL mode with ``synchronous=FULL``: a commit that returned survives a crash *and* a power
  loss, so an event is "acknowledged" only once :meth:`EventStore.append` has returned.
  Approvals are appended (committed) before the motion they allow is started.
* Append-only: triggers reject ``UPDATE`` and ``DELETE`` on the table, so an edit needs a
  deliberate schema change, and the hash chain makes any edit or deletion detectable.
* Each record holds ``prev_hash`` (the previous record's ``hash``) and its own
  ``hash = sha256(canonical JSON of the record including prev_hash)``. A cut tail is only
  detectable against an exported head hash: :meth:`EventStore.verify` takes one.

One store is shared by the event loop and worker threads; a lock serialises its single
connection (SQLite serialises writers anyway, and the log is small).
"""

from __future__ import annotations

import hashlib
import json
import math
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

GENESIS_HASH = "0" * 64

_SCHEMA = """
CREATE TABLE IF NOT EXISTS events (
    seq       INTEGER PRIMARY KEY,
    run_id    TEXT    NOT NULL,
    t_wall    REAL    NOT NULL,
    t_s       REAL    NOT NULL,
    kind      TEXT    NOT NULL,
    data      TEXT    NOT NULL,
    prev_hash TEXT    NOT NULL,
    hash      TEXT    NOT NULL UNIQUE
);
CREATE INDEX IF NOT EXISTS events_run ON events(run_id, seq);
CREATE TRIGGER IF NOT EXISTS events_no_update BEFORE UPDATE ON events
BEGIN SELECT RAISE(ABORT, 'the event log is append-only'); END;
CREATE TRIGGER IF NOT EXISTS events_no_delete BEFORE DELETE ON events
BEGIN SELECT RAISE(ABORT, 'the event log is append-only'); END;
"""


class StoreError(RuntimeError):
    """The log cannot be opened or written (a corrupt file, a full disk, a bad value)."""


@dataclass(frozen=True)
class Record:
    """One committed log record. ``t_wall`` is UNIX time (s); ``t_s`` the run's clock (s)."""

    seq: int
    run_id: str
    t_wall: float
    t_s: float
    kind: str
    data: dict[str, Any]
    prev_hash: str
    hash: str

    def to_dict(self) -> dict[str, Any]:
        return {
            "seq": self.seq,
            "run_id": self.run_id,
            "t_wall": self.t_wall,
            "t_s": self.t_s,
            "kind": self.kind,
            "data": self.data,
            "prev_hash": self.prev_hash,
            "hash": self.hash,
        }


@dataclass(frozen=True)
class Verification:
    """Result of checking the chain: ``ok`` with the head, or the first bad record and why."""

    ok: bool
    records: int
    head_hash: str
    first_bad_seq: int | None = None
    reason: str = ""


def _canonical(data: Any) -> str:
    """Deterministic JSON (sorted keys, no NaN/Infinity: they are not JSON)."""
    return json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False)


def record_hash(
    seq: int, run_id: str, t_wall: float, t_s: float, kind: str, data_json: str, prev_hash: str
) -> str:
    """sha256 over every field of the record, including the previous record's hash."""
    body = _canonical(
        {
            "seq": seq,
            "run_id": run_id,
            "t_wall": repr(float(t_wall)),
            "t_s": repr(float(t_s)),
            "kind": kind,
            "data": data_json,
            "prev_hash": prev_hash,
        }
    )
    return hashlib.sha256(body.encode("utf-8")).hexdigest()


class EventStore:
    """Append-only hash-chained event log in one SQLite file (created if missing)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        try:
            self._db = sqlite3.connect(
                str(self.path), check_same_thread=False, isolation_level=None, timeout=10.0
            )
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.executescript(_SCHEMA)
        except sqlite3.DatabaseError as exc:
            raise StoreError(f"{self.path}: cannot open the event log: {exc}") from exc
        mode = self._db.execute("PRAGMA journal_mode").fetchone()[0]
        if str(mode).lower() != "wal":
            raise StoreError(f"{self.path}: WAL mode unavailable (got {mode})")

    def close(self) -> None:
        with self._lock:
            self._db.close()

    # -- writing ---------------------------------------------------------------------------

    def append(self, run_id: str, kind: str, data: dict[str, Any], t_s: float) -> Record:
        """Commit one record (fsync'd, synchronous=FULL) and return it: only then is it acked."""
        if not kind or not isinstance(kind, str):
            raise StoreError("an event needs a non-empty kind")
        if not math.isfinite(t_s):
            raise StoreError(f"event {kind!r}: t_s must be finite, got {t_s!r}")
        try:
            data_json = _canonical(data)
        except (TypeError, ValueError) as exc:
            raise StoreError(f"event {kind!r}: data is not finite JSON: {exc}") from exc
        with self._lock:
            try:
                self._db.execute("BEGIN IMMEDIATE")
                row = self._db.execute(
                    "SELECT seq, hash FROM events ORDER BY seq DESC LIMIT 1"
                ).fetchone()
                seq, prev = (1, GENESIS_HASH) if row is None else (row[0] + 1, row[1])
                t_wall = time.time()
                h = record_hash(seq, run_id, t_wall, t_s, kind, data_json, prev)
                self._db.execute(
                    "INSERT INTO events VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                    (seq, run_id, t_wall, float(t_s), kind, data_json, prev, h),
                )
                self._db.execute("COMMIT")
            except sqlite3.Error as exc:
                if self._db.in_transaction:
                    self._db.execute("ROLLBACK")
                raise StoreError(f"{self.path}: cannot append {kind!r}: {exc}") from exc
        return Record(seq, run_id, t_wall, float(t_s), kind, json.loads(data_json), prev, h)

    # -- reading ---------------------------------------------------------------------------

    def _rows(self, sql: str, args: tuple = ()) -> list[tuple]:
        with self._lock:
            return self._db.execute(sql, args).fetchall()

    @staticmethod
    def _record(row: tuple) -> Record:
        seq, run_id, t_wall, t_s, kind, data, prev, h = row
        return Record(seq, run_id, t_wall, t_s, kind, json.loads(data), prev, h)

    def records(
        self, run_id: str | None = None, after_seq: int = 0, limit: int | None = None
    ) -> list[Record]:
        """Records in order, optionally of one run, after a sequence number, at most ``limit``."""
        sql = "SELECT * FROM events WHERE seq > ?"
        args: list[Any] = [after_seq]
        if run_id is not None:
            sql += " AND run_id = ?"
            args.append(run_id)
        sql += " ORDER BY seq"
        if limit is not None:
            sql += " LIMIT ?"
            args.append(int(limit))
        return [self._record(r) for r in self._rows(sql, tuple(args))]

    def run_ids(self) -> list[str]:
        """Every run in the log, in the order it started."""
        rows = self._rows("SELECT run_id, MIN(seq) AS s FROM events GROUP BY run_id ORDER BY s")
        return [r[0] for r in rows]

    def last(self) -> Record | None:
        rows = self._rows("SELECT * FROM events ORDER BY seq DESC LIMIT 1")
        return self._record(rows[0]) if rows else None

    def head_hash(self) -> str:
        last = self.last()
        return GENESIS_HASH if last is None else last.hash

    def _iter_raw(self, batch: int = 2000) -> Iterator[tuple]:
        after = 0
        while True:
            rows = self._rows(
                "SELECT * FROM events WHERE seq > ? ORDER BY seq LIMIT ?", (after, batch)
            )
            if not rows:
                return
            yield from rows
            after = rows[-1][0]

    def verify(self, expected_head: str | None = None) -> Verification:
        """Recompute the chain; with ``expected_head`` also detect a cut tail."""
        prev, n, expect_seq = GENESIS_HASH, 0, 1
        seen_head = expected_head in (None, GENESIS_HASH)
        for seq, run_id, t_wall, t_s, kind, data, prev_hash, h in self._iter_raw():
            if seq != expect_seq:
                return Verification(False, n, prev, seq, f"sequence gap: expected {expect_seq}")
            if prev_hash != prev:
                return Verification(False, n, prev, seq, "prev_hash does not match the record before")
            if record_hash(seq, run_id, t_wall, t_s, kind, data, prev_hash) != h:
                return Verification(False, n, prev, seq, "hash does not match the record's content")
            prev, n, expect_seq = h, n + 1, seq + 1
            seen_head = seen_head or h == expected_head
        if not seen_head:
            return Verification(
                False, n, prev, None, f"expected head {expected_head} is not in the log (cut tail?)"
            )
        return Verification(True, n, prev)
