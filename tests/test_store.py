"""The durable log: append-only, hash-chained, tamper-evident, WAL + synchronous=FULL."""

from __future__ import annotations

import json
import math
import sqlite3
from pathlib import Path

import pytest

from console.commands import log_verify
from console.store import GENESIS_HASH, EventStore, StoreError


@pytest.fixture
def store(tmp_path):
    s = EventStore(tmp_path / "log.db")
    yield s
    s.close()


def _fill(store: EventStore, n: int = 5) -> list:
    return [store.append("run-1", "phase", {"i": i, "phase": "insert"}, t_s=0.5 * i) for i in range(n)]


def test_append_chains_and_verifies(store):
    recs = _fill(store)
    assert recs[0].prev_hash == GENESIS_HASH
    assert [r.seq for r in recs] == [1, 2, 3, 4, 5]
    for a, b in zip(recs, recs[1:]):
        assert b.prev_hash == a.hash
    v = store.verify()
    assert v.ok and v.records == 5 and v.head_hash == recs[-1].hash
    assert store.records(run_id="run-1", after_seq=3) == recs[3:]


def test_pragmas_are_durable(store):
    db = sqlite3.connect(store.path)
    assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert store._db.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL


def test_update_and_delete_are_refused(store):
    _fill(store, 2)
    db = sqlite3.connect(store.path)
    with pytest.raises(sqlite3.IntegrityError, match="append-only"):
        db.execute("UPDATE events SET kind='x' WHERE seq=1")
    with pytest.raises(sqlite3.IntegrityError, match="append-only"):
        db.execute("DELETE FROM events WHERE seq=2")


EVENT_TRIGGERS = ("events_no_update", "events_no_delete", "events_append_only", "events_no_replace")
NEW_TRIGGERS = ("events_no_replace", "meta_no_replace")  # what a log from before them lacks


def _tamper(path, sql: str) -> None:
    """What someone with write access to the database file can do: drop the triggers."""
    db = sqlite3.connect(path)
    db.executescript("".join(f"DROP TRIGGER IF EXISTS {t};" for t in EVENT_TRIGGERS) + sql)
    db.close()


def _recompute(path, key: bytes | None) -> None:
    """Rewrite every hash from the first record on, as a forger would (with a guessed key,
    or plain sha256 as the chain was before it was keyed)."""
    import hashlib
    import hmac as hmac_

    from console.store import _canonical

    db = sqlite3.connect(path)
    prev = GENESIS_HASH
    for seq, run_id, t_wall, t_s, kind, data in db.execute(
            "SELECT seq, run_id, t_wall, t_s, kind, data FROM events ORDER BY seq").fetchall():
        body = _canonical({"seq": seq, "run_id": run_id, "t_wall": repr(float(t_wall)),
                           "t_s": repr(float(t_s)), "kind": kind, "data": data, "prev_hash": prev}).encode()
        h = (hmac_.new(key, body, hashlib.sha256) if key else hashlib.sha256(body)).hexdigest()
        db.execute("UPDATE events SET prev_hash=?, hash=? WHERE seq=?", (prev, h, seq))
        prev = h
    db.commit()
    db.close()


def test_insert_or_replace_is_refused_with_the_triggers_in_place(store):
    _fill(store, 3)
    db = sqlite3.connect(store.path)
    row = db.execute("SELECT * FROM events WHERE seq=2").fetchone()
    forged = (row[0], row[1], row[2], row[3], "forged", *row[5:])
    for sql in ("INSERT OR REPLACE INTO events VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                "REPLACE INTO events VALUES (?, ?, ?, ?, ?, ?, ?, ?)"):
        with pytest.raises(sqlite3.IntegrityError, match="append-only"):
            db.execute(sql, forged)
    with pytest.raises(sqlite3.IntegrityError, match="append-only"):  # not the next seq
        db.execute("INSERT INTO events VALUES (?, ?, ?, ?, ?, ?, ?, ?)", (9, *forged[1:7], "x" * 64))
    db.close()
    assert [r.kind for r in store.records()] == ["phase"] * 3 and store.verify().ok


def _refused_replaces(path) -> None:
    """REPLACE deletes the row it collides with (the delete trigger does not fire): through
    the UNIQUE hash with the next seq, and in meta. Every one must be refused."""
    db = sqlite3.connect(path)
    n = db.execute("SELECT MAX(seq) FROM events").fetchone()[0]
    row = db.execute("SELECT * FROM events WHERE seq=2").fetchone()
    for sql in ("INSERT OR REPLACE INTO events VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                "REPLACE INTO events VALUES (?, ?, ?, ?, ?, ?, ?, ?)"):
        with pytest.raises(sqlite3.IntegrityError, match="already there"):
            db.execute(sql, (n + 1, *row[1:]))  # the next seq, row 2's hash
    key = db.execute("SELECT v FROM meta WHERE k='key_id'").fetchone()[0]
    for sql in ("INSERT OR REPLACE INTO meta VALUES ('key_id', 'f0f0f0f0f0f0f0f0')",
                "REPLACE INTO meta VALUES ('key_id', 'f0f0f0f0f0f0f0f0')",
                "INSERT OR IGNORE INTO meta VALUES ('key_id', 'f0f0f0f0f0f0f0f0')"):
        with pytest.raises(sqlite3.IntegrityError, match="append-only"):
            db.execute(sql)
    assert db.execute("SELECT COUNT(*), MAX(seq) FROM events").fetchone() == (n, n)
    assert db.execute("SELECT v FROM meta WHERE k='key_id'").fetchone()[0] == key
    db.close()


def test_replace_through_the_unique_hash_or_in_meta_is_refused(store):
    _fill(store, 3)
    _refused_replaces(store.path)
    assert [r.seq for r in store.records()] == [1, 2, 3] and store.verify().ok


def test_a_log_from_the_older_schema_gets_the_new_triggers_when_opened(tmp_path):
    db = tmp_path / "log.db"
    s = EventStore(db)
    _fill(s, 3)
    s.close()
    con = sqlite3.connect(db)
    con.executescript("".join(f"DROP TRIGGER {t};" for t in NEW_TRIGGERS))  # the older schema
    hole = sqlite3.connect(tmp_path / "copy.db")
    con.backup(hole)
    con.close()
    hole.execute("REPLACE INTO events SELECT 4, run_id, t_wall, t_s, kind, data, prev_hash, hash "
                 "FROM events WHERE seq=2")
    assert [r[0] for r in hole.execute("SELECT seq FROM events")] == [1, 3, 4]  # what it let through
    hole.close()
    EventStore(db, writer=False).close()  # opening it, even to verify, adds the triggers
    _refused_replaces(db)
    for _ in range(2):  # the writer's key-id line must not trip meta_no_replace
        s = EventStore(db)
        s.append("run-2", "phase", {}, 0.0)
        s.close()
    s = EventStore(db, writer=False)
    v = s.verify()
    s.close()
    assert v.ok and v.records == 5


# Each way of rewriting history, done to a log of 5 records: the first bad seq it must name.
TAMPER = {
    "edit": (lambda p: _tamper(p, "UPDATE events SET data='{\"i\":99,\"phase\":\"insert\"}' WHERE seq=3;"), 3),
    "edit_and_recompute_sha256": (lambda p: (_tamper(p, "UPDATE events SET kind='forged' WHERE seq=2;"),
                                             _recompute(p, None)), 1),
    "edit_and_recompute_guessed_key": (lambda p: (_tamper(p, "UPDATE events SET kind='forged' WHERE seq=2;"),
                                                  _recompute(p, b"0" * 32)), 1),
    "delete_last_row": (lambda p: _tamper(p, "DELETE FROM events WHERE seq=5;"), 5),
    "delete_last_three": (lambda p: _tamper(p, "DELETE FROM events WHERE seq>=3;"), 3),
    "delete_middle": (lambda p: _tamper(p, "DELETE FROM events WHERE seq=2;"), 2),
    "delete_and_renumber": (lambda p: (_tamper(p, "DELETE FROM events WHERE seq=2; "
                                                  "UPDATE events SET seq=seq-1 WHERE seq>2;"),
                                       _recompute(p, None)), 1),
    "insert_or_replace": (lambda p: _tamper(p, "INSERT OR REPLACE INTO events SELECT seq, run_id, t_wall, "
                                               "t_s, 'forged', data, prev_hash, hash FROM events WHERE seq=4;"), 4),
    "reorder": (lambda p: _tamper(p, "UPDATE events SET seq=100 WHERE seq=2; UPDATE events SET seq=2 "
                                     "WHERE seq=3; UPDATE events SET seq=3 WHERE seq=100;"), 2),
    # The checkpoints that would name the cut tail go too: no record may be left uncovered.
    "delete_last_rows_and_the_heads_file": (lambda p: (_tamper(p, "DELETE FROM events WHERE seq>=4;"),
                                                       _heads(p).unlink()), 1),
    "delete_last_rows_and_empty_the_heads_file": (lambda p: (_tamper(p, "DELETE FROM events WHERE seq>=4;"),
                                                             _heads(p).write_text("")), 1),
    "delete_the_heads_file_and_go_on_writing": (lambda p: (_tamper(p, "DELETE FROM events WHERE seq>=4;"),
                                                           _heads(p).unlink(), _append(p, 2)), 1),
}


def _heads(db) -> Path:
    return db.with_name(db.name + ".heads")


def _append(db, n: int) -> None:
    """The console started again on the tampered log and wrote ``n`` records (covered)."""
    s = EventStore(db)
    for i in range(n):
        s.append("run-2", "console.run_start", {"i": i}, 0.0)
    s.close()


@pytest.mark.parametrize("how", sorted(TAMPER))
def test_plain_log_verify_detects_every_rewrite(tmp_path, capsys, how):
    from console.cli import main

    db = tmp_path / "log.db"
    s = EventStore(db)
    _fill(s)
    s.close()
    assert main(["log", "verify", "--db", str(db)]) == 0
    capsys.readouterr()
    tamper, first_bad = TAMPER[how]
    tamper(db)
    assert main(["log", "verify", "--db", str(db)]) == 1
    out = capsys.readouterr().out
    assert f"BROKEN at seq {first_bad}:" in out, out
    if "heads" in how:  # the missing checkpoints are what it names
        assert "log.db.heads" in out and ("is missing" in out or "no signed checkpoint" in out), out


def test_a_damaged_row_is_a_clear_error_not_a_traceback(tmp_path, capsys):
    from console.cli import main

    db = tmp_path / "log.db"
    s = EventStore(db)
    _fill(s, 3)
    s.close()
    _tamper(db, "UPDATE events SET data='{not json' WHERE seq=2; UPDATE events SET t_wall='noon' WHERE seq=3;")
    s = EventStore(db)
    with pytest.raises(StoreError, match="record 2 is damaged"):
        s.records()
    v = s.verify()
    assert not v.ok and v.first_bad_seq == 2
    s.close()
    assert main(["log", "verify", "--db", str(db)]) == 1
    assert "BROKEN at seq 2" in capsys.readouterr().out


def test_the_key_is_a_private_file_made_once(tmp_path):
    import os

    from console.store import default_key_path, load_key

    key_file = default_key_path()  # the test's own (conftest): never the user's
    a = EventStore(tmp_path / "a.db")
    assert key_file.is_file() and (key_file.stat().st_mode & 0o777) == 0o600
    k = key_file.read_text()
    a.close()
    EventStore(tmp_path / "b.db").close()
    assert key_file.read_text() == k  # one key per installation, not per log
    os.chmod(key_file, 0o644)
    with pytest.raises(StoreError, match="chmod 600"):
        load_key(key_file)
    os.chmod(key_file, 0o600)


def test_another_key_does_not_verify(tmp_path, capsys):
    from console.cli import main

    db = tmp_path / "log.db"
    s = EventStore(db)
    _fill(s, 2)
    s.close()
    other = tmp_path / "other.key"
    EventStore(tmp_path / "x.db", key_path=other).close()
    assert main(["log", "verify", "--db", str(db), "--key", str(other)]) == 1
    assert "another key" in capsys.readouterr().out
    assert main(["log", "verify", "--db", str(db), "--key", str(tmp_path / "none.key")]) == 2


def test_a_torn_checkpoint_line_after_a_crash_is_ignored(store):
    _fill(store, 2)
    with open(store.heads_path, "a") as f:
        f.write('{"seq": 3, "head": "ab')  # killed mid-write: record 3 was never acknowledged
    assert store.verify().ok
    store.close()
    again = EventStore(store.path)
    again.append("run-1", "phase", {}, 1.0)
    v = again.verify()
    assert v.ok and v.records == 3 and v.checkpoints == 3
    again.close()


def _drop_last_checkpoints(store: EventStore, n: int) -> None:
    lines = store.heads_path.read_text().splitlines(keepends=True)
    store.heads_path.write_text("".join(lines[:-n]))


def test_a_crash_between_commit_and_checkpoint_may_leave_one_record_uncovered(tmp_path):
    """Killed after a COMMIT but before its checkpoint: that one record has none, at the end
    or (once the console wrote on) in the middle. Two in a row are a cut checkpoint file."""
    s = EventStore(tmp_path / "log.db")
    _fill(s, 4)
    _drop_last_checkpoints(s, 1)  # the crash
    v = s.verify()
    assert v.ok and v.checkpoints == 3
    s.append("run-1", "phase", {}, 1.0)  # the restart writes on, covered again
    assert s.verify().ok
    _drop_last_checkpoints(s, 1)  # and crashes the same way once more: 4 and 5 uncovered
    v = s.verify()
    assert not v.ok and v.first_bad_seq == 4 and "after seq 3" in v.reason, v
    s.close()
    empty = EventStore(tmp_path / "new.db", writer=False)
    assert empty.verify().ok and not empty.heads_path.exists()  # no records: nothing to cover
    empty.close()


def test_export_verifies_offline_and_detects_edits(tmp_path, capsys):
    import json as json_

    from console.cli import main

    db, out = tmp_path / "log.db", tmp_path / "out" / "run.jsonl"
    s = EventStore(db)
    recs = _fill(s)
    s.close()
    assert main(["log", "export", "--db", str(db), "--out", str(out)]) == 0
    capsys.readouterr()
    db.unlink()  # offline: the database is gone
    assert main(["log", "verify", "--export", str(out)]) == 0
    assert "ok: 5 records" in capsys.readouterr().out
    lines = out.read_text().splitlines()
    head = json_.loads(lines[-1])
    assert head["type"] == "head" and head["seq"] == 5 and head["head"] == recs[-1].hash
    cases = {
        "cut": lines[:-2] + lines[-1:],  # last record dropped, head kept
        "no_head": lines[:-1],
        "edit": lines[:2] + [lines[2].replace('"i\\":1', '"i\\":7')] + lines[3:],
    }
    assert cases["edit"] != lines
    for name, body in cases.items():
        bad = tmp_path / f"{name}.jsonl"
        bad.write_text("\n".join(body) + "\n")
        assert main(["log", "verify", "--export", str(bad)]) == 1, name
        capsys.readouterr()


def test_non_finite_values_are_rejected_and_nothing_written(store):
    _fill(store, 1)
    with pytest.raises(StoreError):
        store.append("run-1", "estimate", {"x": math.nan}, t_s=1.0)
    with pytest.raises(StoreError):
        store.append("run-1", "estimate", {}, t_s=math.inf)
    with pytest.raises(StoreError):
        store.append("run-1", "", {}, t_s=1.0)
    assert len(store.records()) == 1 and store.verify().ok


def test_reopen_keeps_the_chain(tmp_path):
    a = EventStore(tmp_path / "log.db")
    r1 = a.append("run-a", "start", {}, 0.0)
    a.close()
    b = EventStore(tmp_path / "log.db")
    r2 = b.append("run-b", "start", {}, 0.0)
    assert r2.prev_hash == r1.hash and b.run_ids() == ["run-a", "run-b"]
    assert b.verify().ok
    b.close()


def test_log_verify_command(tmp_path, capsys):
    from console.cli import main

    db = tmp_path / "log.db"
    s = EventStore(db)
    _fill(s)
    s.close()
    assert main(["log", "verify", "--db", str(db)]) == 0
    assert "ok: 5 records" in capsys.readouterr().out
    _tamper(db, "UPDATE events SET kind='forged' WHERE seq=4;")
    assert main(["log", "verify", "--db", str(db)]) == 1
    assert "BROKEN at seq 4" in capsys.readouterr().out
    assert main(["log", "verify", "--db", str(tmp_path / "missing.db")]) == 2
    assert log_verify.DEFAULT_DB.endswith(".db")
    out = tmp_path / "new" / "dir" / "verify.json"  # folders are created
    assert main(["log", "verify", "--db", str(db), "--json", str(out)]) == 1
    got = json.loads(out.read_text())
    assert got["ok"] is False and got["first_bad_seq"] == 4 and got["records"] == 3
