"""`stitch bench dds`: pause -> remote hold latency across the DDS hop, and motion after it.

Starts the `stitch sim-dvrk --dds` stand-in in another process (or uses one already on
``--domain`` with ``--attach``), connects the DDS backend and, while both arms move, sends
``pause`` to both (``Bimanual.state_command``, as a console pause does). It measures:

* **pause -> remote hold**: from just before the first ``state_command`` is published to
  the moment both arms' ``operating_state`` came back PAUSED from the other process;
* **motion after hold**: the largest change of either arm's ``measured_cp`` position over
  the 0.3 s after the hold was confirmed; it must be exactly 0.

Target: p99 <= 30 ms, the dVRK's own PC-to-controller watchdog period.
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import time
from pathlib import Path

from console.errors import UserError
from console.files import write_json


def register(add) -> None:
    p = add("bench", "dds", "pause -> remote hold latency over DDS against the sim-dvrk stand-in (p50/p99)")
    p.add_argument("--pauses", type=int, default=40, help="pauses to time (default 40)")
    p.add_argument("--domain", type=int, default=None, help="DDS domain (default: a random one, 100-230)")
    p.add_argument("--attach", action="store_true", help="use a stand-in (or robot!) already on --domain")
    p.add_argument("--seed", type=int, default=0, help="pause timing seed (default 0)")
    p.add_argument("--json", dest="json_out", default=None, help="write the results as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from console.backends.dds_robot import DdsRobotConfig, NoRobot, connect
    from core.robot import OperatingState

    if not 1 <= args.pauses <= 10_000:
        raise UserError(f"--pauses: must be 1-10000, got {args.pauses}")
    if args.attach and args.domain is None:
        raise UserError("--attach needs --domain")
    rng = np.random.default_rng(args.seed)
    domain = args.domain if args.domain is not None else int(np.random.default_rng().integers(100, 231))
    proc = None
    if not args.attach:
        from console.backends.dds import LOOPBACK_CONFIG

        os.environ.setdefault("CYCLONEDDS_URI", LOOPBACK_CONFIG)  # this host only, for us and the stand-in
        root = Path(__file__).resolve().parents[2]
        proc = subprocess.Popen([sys.executable, "-m", "console.cli", "sim-dvrk", "--dds", "--domain", str(domain),
                                 "--camera-hz", "0"], cwd=root, env={**os.environ, "PYTHONPATH": str(root)},
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        try:
            robot = connect(DdsRobotConfig(domain_id=domain, connect_timeout_s=30.0))
        except NoRobot as exc:
            raise UserError(str(exc)) from None
        arms = list(robot.arms.values())
        starts = [a.measured_cp().T for a in arms]
        lat, moved = [], []
        for i in range(args.pauses):
            sign = 1.0 if i % 2 == 0 else -1.0
            for a, T in zip(arms, starts):
                goal = T.copy()
                goal[1, 3] += sign * 0.01
                a.move_cp(goal)
            time.sleep(float(rng.uniform(0.05, 0.2)))
            t0 = time.perf_counter()
            for a in arms:
                a.state_command("pause")
            lat.append(time.perf_counter() - t0)
            if any(a.operating_state() is not OperatingState.PAUSED for a in arms):
                raise UserError("an arm did not report PAUSED")
            p0 = [a.measured_cp().position for a in arms]
            time.sleep(0.3)
            moved.append(max(float(np.linalg.norm(a.measured_cp().position - p)) for a, p in zip(arms, p0)))
            for a in arms:
                a.state_command("resume")
        for a, T in zip(arms, starts):
            a.move_cp(T).wait(10.0)
        robot.close()
    finally:
        if proc is not None:
            proc.kill()
            proc.wait(10)
    ms = np.asarray(lat) * 1000.0
    result = {
        "pauses": len(ms), "domain": domain,
        "pause_to_remote_hold_ms": {"p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99)),
                                    "max": float(ms.max())},
        "motion_after_hold_m_max": max(moved),
        "target_p99_ms": 30.0,
    }
    r = result["pause_to_remote_hold_ms"]
    print(f"pause -> remote hold over DDS ({len(ms)} pauses, both arms): p50 {r['p50']:.1f} ms, "
          f"p99 {r['p99']:.1f} ms, max {r['max']:.1f} ms (target p99 <= 30 ms)")
    print(f"motion after hold: max {max(moved) * 1000:.4f} mm over 0.3 s")
    if args.json_out:
        write_json(args.json_out, result)
    ok = r["p99"] <= 30.0 and max(moved) == 0.0 and math.isfinite(r["p99"])
    return 0 if ok else 1
