"""kill -9 in the middle of writing: the log verifies and no acknowledged event is lost."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from console.store import EventStore

ROOT = Path(__file__).resolve().parents[1]

_WRITER = """
import sys
from console.store import EventStore
s = EventStore(sys.argv[1])
i = 0
while True:
    r = s.append("crash", "tick", {"i": i, "pad": "x" * 200}, t_s=float(i))
    print(r.seq, r.hash, flush=True)  # the acknowledgement: only after the commit returned
    i += 1
"""


def test_kill9_during_writes_loses_no_acknowledged_event(tmp_path):
    db = tmp_path / "crash.db"
    rng = np.random.default_rng(0)
    acked: dict[int, str] = {}
    for _cycle in range(4):
        proc = subprocess.Popen(
            [sys.executable, "-c", _WRITER, str(db)],
            cwd=ROOT, stdout=subprocess.PIPE, text=True,
        )
        assert proc.stdout is not None
        first = proc.stdout.readline()  # wait until it is writing
        acked[int(first.split()[0])] = first.split()[1]
        time.sleep(float(rng.uniform(0.05, 0.3)))
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        for line in proc.stdout.read().splitlines():
            parts = line.split()
            if len(parts) == 2:
                acked[int(parts[0])] = parts[1]
    store = EventStore(db)
    v = store.verify()
    assert v.ok, v.reason
    have = {r.seq: r.hash for r in store.records()}
    assert len(acked) > 20
    assert all(have.get(seq) == h for seq, h in acked.items())
    store.close()
