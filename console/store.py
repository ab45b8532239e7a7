"""The durable intervention log: an append-only, keyed hash chain in SQLite, with signed heads.

Why this shape (see FIELD-NOTES, "Durable logs", and 21 CFR Part 11's audit trail):

* WAL mode with ``synchronous=FULL``: a commit that returned survives a crash *and* a power
  loss, so an event is "acknowledged" only once :meth:`EventStore.append` has returned.
  Approvals are appended (committed) before the motion they allow is started.
* Append-only in the database: triggers refuse ``UPDATE``, ``DELETE``, any ``INSERT`` that
  is not the next sequence number, and any whose seq or hash is already there. The last
  matters for ``INSERT OR REPLACE``: its conflict resolution deletes the row it collides
  with (through the ``UNIQUE`` hash too) without firing the delete trigger, but BEFORE
  INSERT triggers run first. ``meta`` is guarded the same way. The triggers are made with
  ``IF NOT EXISTS`` on every open, so a log from an older schema gets the new ones.
* Each record holds ``prev_hash`` (the previous record's ``hash``) and its own
  ``hash = HMAC-SHA256(key, canonical JSON of the record including prev_hash)``. The key is
  a per-installation secret kept outside the database (:func:`default_key_path`, file mode
  0600, created on first run), so whoever can edit the database cannot recompute the chain.
* After every commit a signed head checkpoint (``seq``, ``hash``, HMAC) is appended to a
  separate append-only file beside the database (``<db>.heads``). Deleting the last rows
  (even with the chain recomputed) leaves a checkpoint naming a record that is gone; deleting
  or emptying the file as well leaves records that no checkpoint covers (every record has
  one, but for the last one written before a crash), which :meth:`EventStore.verify` names.
* :meth:`EventStore.export` writes the records and a signed head to JSON lines that
  :func:`verify_export` checks without the database.

One store is shared by the event loop and worker threads; a lock serialises its single
connection (SQLite serialises writers anyway, and the log is small).
"""

from __future__ import annotations

import hashlib
import hmac
import json
import math
import os
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator

GENESIS_HASH = "0" * 64
KEY_ENV = "STITCH_LOG_KEY"  # overrides the key file's path
EXPORT_FORMAT = "stitch-log-export/1"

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
CREATE TRIGGER IF NOT EXISTS events_append_only BEFORE INSERT ON events
WHEN NEW.seq IS NOT (SELECT IFNULL(MAX(seq), 0) + 1 FROM events)
BEGIN SELECT RAISE(ABORT, 'the event log is append-only: only the next seq may be inserted'); END;
CREATE TRIGGER IF NOT EXISTS events_no_replace BEFORE INSERT ON events
WHEN EXISTS (SELECT 1 FROM events WHERE seq = NEW.seq OR hash = NEW.hash)
BEGIN SELECT RAISE(ABORT, 'the event log is append-only: that seq or hash is already there'); END;
CREATE TABLE IF NOT EXISTS meta (k TEXT PRIMARY KEY, v TEXT NOT NULL);
CREATE TRIGGER IF NOT EXISTS meta_no_replace BEFORE INSERT ON meta
WHEN EXISTS (SELECT 1 FROM meta WHERE k = NEW.k)
BEGIN SELECT RAISE(ABORT, 'the log metadata is append-only'); END;
CREATE TRIGGER IF NOT EXISTS meta_no_update BEFORE UPDATE ON meta
BEGIN SELECT RAISE(ABORT, 'the log metadata is append-only'); END;
CREATE TRIGGER IF NOT EXISTS meta_no_delete BEFORE DELETE ON meta
BEGIN SELECT RAISE(ABORT, 'the log metadata is append-only'); END;
"""


class StoreError(RuntimeError):
    """The log cannot be opened, read or written (a corrupt file, a full disk, a bad value)."""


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
    checkpoints: int = 0  # signed heads checked

    def describe(self) -> str:
        if self.ok:
            return f"{self.records} records, chain and {self.checkpoints} signed heads intact"
        where = f"at seq {self.first_bad_seq}: " if self.first_bad_seq is not None else ""
        return f"{where}{self.reason} ({self.records} records verified before it)"


# --- the key ----------------------------------------------------------------------------


def default_key_path() -> Path:
    """``$STITCH_LOG_KEY``, else ``$XDG_CONFIG_HOME/stitch/log.key`` (``~/.config/stitch``)."""
    env = os.environ.get(KEY_ENV)
    if env:
        return Path(env)
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "stitch" / "log.key"


def load_key(path: str | Path | None = None, create: bool = False) -> bytes:
    """The installation's log key (32 random bytes, hex in a 0600 file); made if ``create``."""
    p = Path(path) if path is not None else default_key_path()
    if create and not p.exists():
        p.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        try:
            fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        except FileExistsError:
            pass  # another process made it meanwhile: use that one
        else:
            with os.fdopen(fd, "w") as f:
                f.write(os.urandom(32).hex() + "\n")
                f.flush()
                os.fsync(f.fileno())
    try:
        mode = p.stat().st_mode
        text = p.read_text().strip()
    except FileNotFoundError:
        raise StoreError(f"{p}: no log key here (the console makes one on its first run; "
                         f"set {KEY_ENV} to use another file)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise StoreError(f"{p}: cannot read the log key: {exc}") from None
    if mode & 0o077:
        raise StoreError(f"{p}: the log key is readable by others (mode {mode & 0o777:o}); "
                         f"run: chmod 600 {p}")
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) < 16:
        raise StoreError(f"{p}: not a log key (expected hex, at least 16 bytes)")
    return key


def key_id(key: bytes) -> str:
    """A public name for a key (says which key wrote a log, reveals nothing of it)."""
    return hmac.new(key, b"stitch log key id", hashlib.sha256).hexdigest()[:16]


# --- hashing ----------------------------------------------------------------------------


def _canonical(data: Any) -> str:
    """Deterministic JSON (sorted keys, no NaN/Infinity: they are not JSON)."""
    return json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False)


def record_hash(
    key: bytes, seq: int, run_id: str, t_wall: float, t_s: float, kind: str, data_json: str,
    prev_hash: str,
) -> str:
    """HMAC-SHA256 over every field of the record, including the previous record's hash."""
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
    return hmac.new(key, body.encode("utf-8"), hashlib.sha256).hexdigest()


def checkpoint_mac(key: bytes, seq: int, head: str, t_wall: float) -> str:
    msg = f"stitch head checkpoint|{seq}|{head}|{float(t_wall)!r}".encode()
    return hmac.new(key, msg, hashlib.sha256).hexdigest()


def _signed_head(key: bytes, seq: int, head: str) -> dict[str, Any]:
    t = time.time()
    return {"seq": seq, "head": head, "t_wall": t, "mac": checkpoint_mac(key, seq, head, t)}


def _check_head(key: bytes, c: Any) -> bool:
    try:
        want = checkpoint_mac(key, int(c["seq"]), str(c["head"]), float(c["t_wall"]))
        return hmac.compare_digest(want, str(c["mac"]))
    except (KeyError, TypeError, ValueError):
        return False


_Row = tuple  # (seq, run_id, t_wall, t_s, kind, data_json, prev_hash, hash), as stored


def _check_chain(key: bytes, rows: Iterable[_Row], heads: list[dict[str, Any]]) -> Verification:
    """Recompute the keyed chain and compare it with signed ``heads`` (sorted by seq)."""
    prev, n, expect_seq = GENESIS_HASH, 0, 1
    hi = 0  # next checkpoint to match
    for row in rows:
        try:
            seq, run_id, t_wall, t_s, kind, data, prev_hash, h = row
            if not isinstance(seq, int):
                raise TypeError(f"seq is {type(seq).__name__}")
            good = record_hash(key, seq, str(run_id), float(t_wall), float(t_s), str(kind), str(data),
                               str(prev_hash))
        except (TypeError, ValueError) as exc:
            bad = row[0] if row and isinstance(row[0], int) else expect_seq
            return Verification(False, n, prev, bad, f"damaged record ({exc})", hi)
        if seq != expect_seq:
            return Verification(False, n, prev, expect_seq,
                                f"record missing or renumbered (found seq {seq} next)", hi)
        if prev_hash != prev:
            return Verification(False, n, prev, seq, "prev_hash does not match the record before", hi)
        if not hmac.compare_digest(good, str(h)):
            return Verification(False, n, prev, seq, "hash does not match the record's content "
                                "(edited, or written with another key)", hi)
        while hi < len(heads) and heads[hi]["seq"] == seq:
            if heads[hi]["head"] != h:
                return Verification(False, n, prev, seq, "differs from the signed head checkpoint "
                                    "of this seq (rewritten)", hi)
            hi += 1
        prev, n, expect_seq = h, n + 1, seq + 1
    if hi < len(heads):
        return Verification(False, n, prev, expect_seq,
                            f"missing: a signed checkpoint says the log reached seq "
                            f"{heads[-1]['seq']} (records deleted from the end)", hi)
    return Verification(True, n, prev, checkpoints=hi)


def _uncovered(last_seq: int, covered: list[int]) -> int | None:
    """The first of two records in a row that no signed checkpoint covers (None if none).

    A checkpoint follows every commit, so only a crash between a commit and its checkpoint
    leaves a record uncovered, and the next commit after the restart is covered again. Two
    in a row (at the end, where a cut tail would be, or further back) mean the checkpoint
    file was deleted or cut."""
    prev = 0
    for seq in (*covered, last_seq + 1):  # last_seq + 1: the tail may end one uncovered
        if seq - prev > 2:
            return prev + 1
        prev = seq
    return None


def _uncovered_reason(heads_name: str, first: int, last_seq: int, heads: list[dict[str, Any]]) -> str:
    newer = [c["seq"] for c in heads if c["seq"] > first]
    if not newer:
        since = f"after seq {first - 1}" if first > 1 else "at all"
        return (f"no signed checkpoint {since} in {heads_name}, but the log goes on to seq "
                f"{last_seq}: records may have been deleted from the end and the checkpoints cut")
    return (f"records {first}..{newer[0] - 1} have no signed checkpoint in {heads_name} "
            "(the file was deleted or cut while the log went on)")


class EventStore:
    """Append-only keyed hash chain in one SQLite file (created if missing).

    ``key_path``: the installation's key (default :func:`default_key_path`); ``writer=False``
    opens an existing log to read and verify only (no key is created, nothing is written).
    """

    def __init__(self, path: str | Path, key_path: str | Path | None = None, writer: bool = True) -> None:
        self.path = Path(path)
        self.heads_path = self.path.with_name(self.path.name + ".heads")
        self.key_path = Path(key_path) if key_path is not None else default_key_path()
        self._key = load_key(self.key_path, create=writer)
        self._lock = threading.Lock()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._db = sqlite3.connect(
                str(self.path), check_same_thread=False, isolation_level=None, timeout=10.0
            )
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.executescript(_SCHEMA)
            if writer:
                # Not INSERT OR IGNORE: meta_no_replace would abort it once the id is there.
                self._db.execute("INSERT INTO meta SELECT 'key_id', ? WHERE NOT EXISTS "
                                 "(SELECT 1 FROM meta WHERE k = 'key_id')", (key_id(self._key),))
            mode = self._db.execute("PRAGMA journal_mode").fetchone()[0]
        except sqlite3.DatabaseError as exc:
            raise StoreError(f"{self.path}: cannot open the event log: {exc}") from exc
        if str(mode).lower() != "wal":
            raise StoreError(f"{self.path}: WAL mode unavailable (got {mode})")
        self._heads = None
        if writer:
            self._drop_torn_head()
            self._heads = open(self.heads_path, "a", encoding="utf-8")  # noqa: SIM115 - kept open

    def _drop_torn_head(self) -> None:
        """A last line without its newline was cut short by a crash before its record was
        acknowledged: remove it, so the next checkpoint starts on a line of its own."""
        try:
            with open(self.heads_path, "r+b") as f:
                size = f.seek(0, os.SEEK_END)
                start = max(0, size - 4096)  # a checkpoint line is ~200 bytes
                f.seek(start)
                tail = f.read()
                if tail and not tail.endswith(b"\n"):
                    f.truncate(start + tail.rfind(b"\n") + 1)
        except FileNotFoundError:
            pass

    def close(self) -> None:
        with self._lock:
            self._db.close()
            if self._heads is not None:
                self._heads.close()

    # -- writing ---------------------------------------------------------------------------

    def append(self, run_id: str, kind: str, data: dict[str, Any], t_s: float) -> Record:
        """Commit one record (fsync'd) and its signed head: only then is it acknowledged."""
        if self._heads is None:
            raise StoreError(f"{self.path}: opened read-only")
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
                seq, prev = (1, GENESIS_HASH) if row is None else (int(row[0]) + 1, str(row[1]))
                t_wall = time.time()
                h = record_hash(self._key, seq, run_id, t_wall, t_s, kind, data_json, prev)
                self._db.execute(
                    "INSERT INTO events VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                    (seq, run_id, t_wall, float(t_s), kind, data_json, prev, h),
                )
                self._db.execute("COMMIT")
            except (sqlite3.Error, ValueError, TypeError) as exc:
                if self._db.in_transaction:
                    self._db.execute("ROLLBACK")
                raise StoreError(f"{self.path}: cannot append {kind!r}: {exc}") from exc
            try:
                self._heads.write(json.dumps(_signed_head(self._key, seq, h)) + "\n")
                self._heads.flush()
                os.fsync(self._heads.fileno())
            except OSError as exc:
                raise StoreError(f"{self.heads_path}: record {seq} committed but its signed "
                                 f"head could not be written: {exc}") from exc
        return Record(seq, run_id, t_wall, float(t_s), kind, json.loads(data_json), prev, h)

    # -- reading ---------------------------------------------------------------------------

    def _rows(self, sql: str, args: tuple = ()) -> list[tuple]:
        with self._lock:
            try:
                return self._db.execute(sql, args).fetchall()
            except sqlite3.Error as exc:
                raise StoreError(f"{self.path}: cannot read the event log: {exc}") from exc

    @staticmethod
    def _record(row: tuple) -> Record:
        seq, run_id, t_wall, t_s, kind, data, prev, h = row
        try:
            parsed = json.loads(data)
            if not isinstance(parsed, dict):
                raise ValueError("data is not a JSON object")
            return Record(int(seq), str(run_id), float(t_wall), float(t_s), str(kind), parsed,
                          str(prev), str(h))
        except (TypeError, ValueError) as exc:
            raise StoreError(f"event log record {seq!r} is damaged: {exc}; "
                             "check it with `stitch log verify`") from None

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
        return [str(r[0]) for r in rows]

    def last(self) -> Record | None:
        rows = self._rows("SELECT * FROM events ORDER BY seq DESC LIMIT 1")
        return self._record(rows[0]) if rows else None

    def head_hash(self) -> str:
        rows = self._rows("SELECT hash FROM events ORDER BY seq DESC LIMIT 1")
        return GENESIS_HASH if not rows else str(rows[0][0])

    def _iter_raw(self, batch: int = 2000) -> Iterator[tuple]:
        after = 0
        while True:
            rows = self._rows(
                "SELECT * FROM events WHERE seq > ? ORDER BY seq LIMIT ?", (after, batch)
            )
            if not rows:
                return
            yield from rows
            if not isinstance(rows[-1][0], int):
                return  # a damaged seq: the chain check stops there
            after = rows[-1][0]

    def signed_heads(self) -> tuple[list[dict[str, Any]], str]:
        """The checkpoint file's signed heads, and a problem with the file ('' if none).

        A last line without its newline is a write cut short by a crash: it is ignored
        (the record it would cover was never acknowledged)."""
        try:
            text = self.heads_path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return [], ""
        except (OSError, UnicodeDecodeError) as exc:
            return [], f"cannot read {self.heads_path.name}: {exc}"
        lines = text.split("\n")
        lines.pop()  # '' after the last newline, or the torn last line
        heads: list[dict[str, Any]] = []
        for i, line in enumerate(lines, 1):
            if not line:
                continue
            try:
                c = json.loads(line)
            except ValueError:
                return heads, f"{self.heads_path.name} line {i} is not a checkpoint"
            if not isinstance(c, dict) or not _check_head(self._key, c):
                return heads, f"{self.heads_path.name} line {i}: bad signature (forged or another key)"
            if heads and c["seq"] <= heads[-1]["seq"]:
                return heads, f"{self.heads_path.name} line {i}: checkpoints out of order"
            heads.append({"seq": int(c["seq"]), "head": str(c["head"])})
        return heads, ""

    def verify(self, expected_head: str | None = None) -> Verification:
        """Recompute the keyed chain and check it against the signed heads (and, if given, an
        exported ``expected_head``): edits, deletions anywhere, renumbering, rewrites with a
        recomputed chain and a cut tail are all reported with the first bad seq."""
        rows = self._rows("SELECT v FROM meta WHERE k = 'key_id'")
        written_by = str(rows[0][0]) if rows else None
        if written_by is not None and written_by != key_id(self._key):
            return Verification(False, 0, GENESIS_HASH, 1, f"the log was written with another key "
                                f"(id {written_by}; {self.key_path} has id {key_id(self._key)})")
        heads, problem = self.signed_heads()
        if problem:
            return Verification(False, 0, GENESIS_HASH, None, problem)
        v = _check_chain(self._key, self._iter_raw(), heads)
        if v.ok and written_by is None and v.records:
            return Verification(False, 0, GENESIS_HASH, 1, "the log has no key id (made before "
                                "keyed hashing, or its metadata was removed)")
        if v.ok and v.records:
            if not self.heads_path.exists():
                return Verification(False, 0, GENESIS_HASH, 1, f"{self.heads_path.name} is missing: "
                                    f"the log has {v.records} records and every commit writes a signed "
                                    "checkpoint there (deleted, so records may have been cut from the end)")
            uncovered = _uncovered(v.records, [c["seq"] for c in heads])
            if uncovered is not None:
                return Verification(False, uncovered - 1, GENESIS_HASH, uncovered, _uncovered_reason(
                    self.heads_path.name, uncovered, v.records, heads), v.checkpoints)
        if v.ok and expected_head not in (None, GENESIS_HASH):
            known = {str(r[0]) for r in self._rows("SELECT hash FROM events")}
            if expected_head not in known:
                return Verification(False, v.records, v.head_hash, None,
                                    f"expected head {expected_head} is not in the log (cut tail?)",
                                    v.checkpoints)
        return v

    # -- export --------------------------------------------------------------------------

    def export(self, out: str | Path) -> Verification:
        """Write every record and a freshly signed head to JSON lines (atomic); the log is
        verified first and nothing is written if it does not verify."""
        v = self.verify()
        if not v.ok:
            return v
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(out.name + ".tmp")
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(json.dumps({"type": "header", "format": EXPORT_FORMAT,
                                "key_id": key_id(self._key), "db": self.path.name}) + "\n")
            last = 0
            for seq, run_id, t_wall, t_s, kind, data, prev, h in self._iter_raw():
                f.write(json.dumps({"type": "record", "seq": seq, "run_id": run_id, "t_wall": t_wall,
                                    "t_s": t_s, "kind": kind, "data": data, "prev_hash": prev,
                                    "hash": h}) + "\n")
                last = seq
            f.write(json.dumps({"type": "head", **_signed_head(self._key, last, v.head_hash)}) + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, out)
        return v


def verify_export(path: str | Path, key_path: str | Path | None = None) -> Verification:
    """Check an exported log offline: its chain, and that it ends at its signed head."""
    key = load_key(key_path)
    p = Path(path)
    try:
        lines = p.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise StoreError(f"{p}: cannot read the export: {exc}") from None
    try:
        items = [json.loads(line) for line in lines if line.strip()]
    except ValueError as exc:
        return Verification(False, 0, GENESIS_HASH, None, f"not JSON lines: {exc}")
    if not items or not isinstance(items[0], dict) or items[0].get("format") != EXPORT_FORMAT:
        return Verification(False, 0, GENESIS_HASH, None, f"not a {EXPORT_FORMAT} file")
    if items[0].get("key_id") != key_id(key):
        return Verification(False, 0, GENESIS_HASH, 1, f"exported with another key (id "
                            f"{items[0].get('key_id')}; this key has id {key_id(key)})")
    head = items[-1]
    if not isinstance(head, dict) or head.get("type") != "head" or not _check_head(key, head):
        return Verification(False, 0, GENESIS_HASH, None,
                            "the export does not end with a validly signed head (cut or forged)")
    body = items[1:-1]
    if body and (not isinstance(body[-1], dict) or body[-1].get("seq") != head.get("seq")):
        return Verification(False, 0, GENESIS_HASH, None,
                            f"the records do not end at the signed head (seq {head.get('seq')})")
    fields = ("seq", "run_id", "t_wall", "t_s", "kind", "data", "prev_hash", "hash")
    rows = []
    for r in body:
        if not isinstance(r, dict) or r.get("type") != "record":
            return Verification(False, len(rows), GENESIS_HASH, None, "an unknown line in the export")
        rows.append(tuple(r.get(k) for k in fields))
    return _check_chain(key, rows, [{"seq": int(head["seq"]), "head": str(head["head"])}]
                        if head["seq"] else [])
