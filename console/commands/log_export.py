"""`stitch log export`: the event log and a signed head as JSON lines, checkable offline with
the installation's key (the head is HMAC-signed: whoever can check it could also forge it)."""

from __future__ import annotations

import argparse
from pathlib import Path

from console.commands.log_verify import DEFAULT_DB
from console.errors import UserError


def register(add) -> None:
    p = add("log", "export", "write the event log with a signed head to JSON lines")
    p.add_argument("--db", default=DEFAULT_DB, help=f"SQLite event log (default {DEFAULT_DB})")
    p.add_argument("--out", required=True, help="the JSON-lines file to write (e.g. run.jsonl)")
    p.add_argument("--key", default=None,
                   help="the log key file (default $STITCH_LOG_KEY or ~/.config/stitch/log.key)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from console.store import EventStore, StoreError

    path = Path(args.db)
    if not path.exists():
        raise UserError(f"{path}: no event log here")
    try:
        store = EventStore(path, key_path=args.key, writer=False)
        try:
            v = store.export(args.out)
        finally:
            store.close()
    except (StoreError, OSError) as exc:
        raise UserError(str(exc)) from exc
    if not v.ok:
        print(f"not exported: the log does not verify: {v.describe()}")
        return 1
    print(f"exported {v.records} records to {args.out}; head {v.head_hash} "
          f"(check it: stitch log verify --export {args.out})")
    return 0
