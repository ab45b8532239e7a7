"""The durable log: append-only, hash-chained, tamper-evident, WAL + synchronous=FULL."""

from __future__ import annotations

import json
import math
import sqlite3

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


def _tamper(path, sql: str) -> None:
    db = sqlite3.connect(path)
    db.executescript(
        "DROP TRIGGER events_no_update; DROP TRIGGER events_no_delete;" + sql
    )
    db.close()


def test_edit_is_detected(store):
    _fill(store)
    _tamper(store.path, "UPDATE events SET data='{\"i\":99,\"phase\":\"insert\"}' WHERE seq=3;")
    v = store.verify()
    assert not v.ok and v.first_bad_seq == 3 and "content" in v.reason


def test_deletion_is_detected(store):
    _fill(store)
    _tamper(store.path, "DELETE FROM events WHERE seq=2;")
    v = store.verify()
    assert not v.ok and v.first_bad_seq == 3


def test_cut_tail_detected_only_against_exported_head(store):
    recs = _fill(store)
    head = store.head_hash()
    _tamper(store.path, "DELETE FROM events WHERE seq=5;")
    assert store.verify().ok  # a cut tail alone looks like a shorter log
    v = store.verify(expected_head=head)
    assert not v.ok and "cut tail" in v.reason
    assert store.verify(expected_head=recs[2].hash).ok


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


def test_log_verify_command_detects_a_cut_tail_with_the_head(tmp_path, capsys):
    from console.cli import main

    db = tmp_path / "log.db"
    s = EventStore(db)
    _fill(s)
    head = s.head_hash()
    s.close()
    _tamper(db, "DELETE FROM events WHERE seq=5;")
    assert main(["log", "verify", "--db", str(db)]) == 0
    capsys.readouterr()
    assert main(["log", "verify", "--db", str(db), "--head", head]) == 1
    assert "cut tail" in capsys.readouterr().out
