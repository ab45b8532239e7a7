"""`stitch log verify`: recompute the event log's hash chain and report the head."""

from __future__ import annotations

import argparse
from pathlib import Path

from console.errors import UserError

DEFAULT_DB = "runs/stitch.db"


def register(add) -> None:
    p = add("log", "verify", "check the event log's hash chain (edits, deletions, a cut tail)")
    p.add_argument("--db", default=DEFAULT_DB, help=f"SQLite event log (default {DEFAULT_DB})")
    p.add_argument(
        "--head", default=None, help="a head hash exported earlier: also detects a cut tail"
    )
    p.add_argument("--json", dest="json_out", default=None, help="write the result as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from console.store import EventStore, StoreError

    path = Path(args.db)
    if not path.exists():
        raise UserError(f"{path}: no event log here (start `stitch demo --db {path}` first)")
    try:
        store = EventStore(path)
    except StoreError as exc:
        raise UserError(str(exc)) from exc
    try:
        v = store.verify(args.head)
        runs = len(store.run_ids())
    finally:
        store.close()
    if v.ok:
        print(f"ok: {v.records} records in {runs} runs, chain intact; head {v.head_hash}")
    else:
        where = f" at seq {v.first_bad_seq}" if v.first_bad_seq is not None else ""
        print(f"BROKEN{where}: {v.reason} ({v.records} records verified before it)")
    if args.json_out:
        from console.files import write_json

        write_json(args.json_out, {
            "ok": v.ok,
            "records": v.records,
            "runs": runs,
            "head_hash": v.head_hash,
            "first_bad_seq": v.first_bad_seq,
            "reason": v.reason,
        })
    return 0 if v.ok else 1
