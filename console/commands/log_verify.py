"""`stitch log verify`: check the event log's keyed chain against its signed heads."""

from __future__ import annotations

import argparse
from pathlib import Path

from console.errors import UserError

DEFAULT_DB = "runs/stitch.db"


def register(add) -> None:
    p = add("log", "verify", "check the event log: edits, deletions, rewrites, a cut tail")
    p.add_argument("--db", default=DEFAULT_DB, help=f"SQLite event log (default {DEFAULT_DB})")
    p.add_argument("--key", default=None,
                   help="the log key file (default $STITCH_LOG_KEY or ~/.config/stitch/log.key)")
    p.add_argument("--head", default=None, help="a head hash exported earlier: must be in the log")
    p.add_argument("--export", default=None,
                   help="check a `stitch log export` file instead of the database (offline, "
                        "but with the installation's key: its head is an HMAC, not a public-key signature)")
    p.add_argument("--json", dest="json_out", default=None, help="write the result as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from console.store import EventStore, StoreError, verify_export

    runs = None
    try:
        if args.export is not None:
            v = verify_export(args.export, args.key)
            what = args.export
        else:
            path = Path(args.db)
            if not path.exists():
                raise UserError(f"{path}: no event log here (start `stitch demo --db {path}` first)")
            store = EventStore(path, key_path=args.key, writer=False)
            try:
                v = store.verify(args.head)
                runs = len(store.run_ids()) if v.ok else None
            finally:
                store.close()
            what = str(path)
    except StoreError as exc:
        raise UserError(str(exc)) from exc
    if v.ok:
        in_runs = f" in {runs} runs" if runs is not None else ""
        print(f"ok: {v.records} records{in_runs}, chain and {v.checkpoints} signed heads intact "
              f"({what}); head {v.head_hash}")
    else:
        where = f" at seq {v.first_bad_seq}" if v.first_bad_seq is not None else ""
        print(f"BROKEN{where}: {v.reason} ({v.records} records verified before it; {what})")
    if args.json_out:
        from console.files import write_json

        write_json(args.json_out, {
            "ok": v.ok,
            "records": v.records,
            "runs": runs,
            "head_hash": v.head_hash,
            "first_bad_seq": v.first_bad_seq,
            "reason": v.reason,
            "checkpoints": v.checkpoints,
        })
    return 0 if v.ok else 1
