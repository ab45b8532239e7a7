"""`stitch bench console`: pause request -> hold latency, and motion after the hold.

The whole console runs in this process (uvicorn in a thread, the controller on the
simulated dVRK with the real-time driver). The bench approves each suture over the API and,
at random moments of a subtask (an arm moving, or the controller estimating the needle with
the arms still), sends ``POST /api/pause`` (no token, as a bystander would). It measures:

* **request -> hold**: from just before the request is sent to the moment both arms have
  been held (``Controller.request_pause`` returned: the arms are PAUSED under the
  simulator's lock, so no later simulator tick can move them);
* **request -> acknowledged**: until the HTTP reply (the pause is in the durable log);
* **request -> PAUSED in status**: until ``GET /api/status`` first shows the phase PAUSED
  (polled every few ms), for pauses during motion and during perception;
* **motion after hold**: the largest change of either arm's measured and true tool pose
  and jaw angle between the hold and 0.3 s later; it must be exactly 0.

Then it resumes and waits for the next random moment.
"""

from __future__ import annotations

import argparse
import json
import contextlib
import math
import sys
import time
from pathlib import Path

from console.errors import UserError
from console.files import write_json
from core.control.machine import ACTIVE, Phase


ACTIVE_PHASES = frozenset(p.value for p in ACTIVE)


def register(add) -> None:
    p = add("bench", "console", "pause request -> hold latency (p50/p99) and motion after hold")
    p.add_argument("--pauses", type=int, default=40, help="pauses to time (default 40)")
    p.add_argument("--seed", type=int, default=0, help="scenario seed and pause timing (default 0)")
    p.add_argument("--speed", type=float, default=2.0, help="simulation pace (default x2)")
    p.add_argument("--max-wall-s", type=float, default=600.0, help="give up after this long")
    p.add_argument("--json", dest="json_out", default=None, help="write the results as JSON")
    p.add_argument("--robot", choices=("sim", "dds"), default="sim",
                   help="sim: the embedded simulator; dds: `stitch sim-dvrk --dds` in another process, "
                        "so a hold is the other process confirming PAUSED over DDS")
    p.set_defaults(func=run)


def _dds_stand_in(folder: Path, seed: int):
    """``stitch sim-dvrk --dds`` on a fresh loopback domain, and the console's run on it."""
    import os
    import subprocess

    import numpy as np

    from console.backends.dds import LOOPBACK_CONFIG
    from console.dds_run import DdsOptions, build_dds_run

    os.environ.setdefault("CYCLONEDDS_URI", LOOPBACK_CONFIG)  # this host only, for us and the stand-in
    domain = int(np.random.default_rng().integers(100, 231))
    reg = folder / "registration.json"
    root = Path(__file__).resolve().parents[2]
    proc = subprocess.Popen([sys.executable, "-m", "console.cli", "sim-dvrk", "--dds", "--domain", str(domain),
                             "--seed", str(seed), "--registration-out", str(reg)], cwd=root,
                            env={**os.environ, "PYTHONPATH": str(root)},
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    end = time.monotonic() + 60
    while not reg.exists() and proc.poll() is None and time.monotonic() < end:
        time.sleep(0.1)
    if not reg.exists():
        proc.kill()
        raise UserError("the sim-dvrk stand-in did not start")
    opts = DdsOptions(domain_id=domain, registration=reg, corrections=True, connect_timeout_s=60.0)
    return proc, lambda config: build_dds_run(config, opts)


def _percentile(xs: list[float], q: float) -> float:
    import numpy as np

    return float(np.percentile(np.asarray(xs), q)) if xs else math.nan


def run(args: argparse.Namespace) -> int:
    import dataclasses
    import secrets
    import socket
    import tempfile
    import threading

    import httpx
    import numpy as np
    import uvicorn
    from tqdm import tqdm

    from console.app import ConsoleConfig, build_simulated_run, create_app
    from core.scenario import scenario_from_dict

    if args.pauses < 1:
        raise UserError(f"--pauses: must be at least 1, got {args.pauses}")
    if not (math.isfinite(args.speed) and 0.1 <= args.speed <= 20):
        raise UserError(f"--speed: must be between 0.1 and 20, got {args.speed}")

    holds: list[tuple[float, dict]] = []
    bundle_box: dict = {}

    def poses(run) -> dict:
        out = {}
        for name in ("g1", "g2"):
            arm = run.robot.arm(name)
            sim = getattr(run.world, "sim", None)  # the simulator's true poses, where there is one
            out[name] = (
                arm.measured_cp().T.copy(),
                sim.true_T_world_tool(name) if sim is not None else arm.measured_cp().T.copy(),
                float(sim.jaw_angle(name) if sim is not None else arm.jaw.measured_js().position[0]),
            )
        return out

    stand_in = None
    tmp = tempfile.TemporaryDirectory(prefix="stitch-bench-console-")
    if args.robot == "dds":
        stand_in, build_robot = _dds_stand_in(Path(tmp.name), args.seed)
    else:
        build_robot = build_simulated_run

    def build(config):
        bundle = build_robot(config)
        run_, driver = bundle.run, bundle.driver
        original = run_.request_pause

        def timed(source: str) -> None:
            original(source)  # returns once both arms report PAUSED (over DDS: the other process)
            t = time.perf_counter()
            with (driver.lock if driver is not None else contextlib.nullcontext()):
                holds.append((t, poses(run_)))

        run_.request_pause = timed
        bundle_box["bundle"] = bundle
        return bundle

    token = secrets.token_urlsafe(12)
    scenario = dataclasses.replace(scenario_from_dict(None), seed=args.seed)
    config = ConsoleConfig(db_path=Path(tmp.name) / "bench.db", key_path=Path(tmp.name) / "bench.key",
                           token=token, scenario=scenario,
                           viser_port=None, speed=args.speed, presence_timeout_s=3600.0,
                           build_run=build)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(create_app(config), host="127.0.0.1", port=port,
                                           log_level="warning"))
    th = threading.Thread(target=server.run, name="console", daemon=True)
    th.start()
    base, auth = f"http://127.0.0.1:{port}", {"Authorization": f"Bearer {token}"}
    rng = np.random.default_rng(args.seed)
    hold_ms: list[float] = []
    ack_ms: list[float] = []
    motion_m: list[float] = []
    motion_jaw: list[float] = []
    paused_motion_ms: list[float] = []
    paused_perception_ms: list[float] = []
    t_start = time.monotonic()
    print(f"bench console: starting the console on the simulator (x{args.speed:g})...", file=sys.stderr)
    try:
        with httpx.Client(base_url=base, timeout=30.0) as http:
            while not server.started:
                if not th.is_alive() or time.monotonic() - t_start > 120:
                    raise UserError("the console did not start")
                time.sleep(0.05)
            run_ = bundle_box["bundle"].run
            bar = tqdm(total=args.pauses, desc="pauses", file=sys.stderr)
            while len(hold_ms) < args.pauses:
                if time.monotonic() - t_start > args.max_wall_s:
                    print("bench console: wall-time limit reached", file=sys.stderr)
                    break
                st = http.get("/api/status").json()
                phase = st["phase"]
                if phase == Phase.AWAITING_APPROVAL.value:
                    http.post("/api/approve", headers=auth, json={
                        "run_id": st["run_id"], "suture": st["suture"], "suture_hash": st["plan"]["suture_hash"],
                        "status_seq": st["last_seq"], "operator": "bench"})
                    continue
                if phase == Phase.PAUSED.value:
                    http.post("/api/resume", json={"operator": "bench"}, headers=auth)
                    continue
                if phase == Phase.REVIEW.value:  # a doubtful estimate: the bench goes ahead with it
                    http.post("/api/accept", json={"operator": "bench"}, headers=auth)
                    continue
                if phase == Phase.FAILED.value:
                    http.post("/api/takeover", json={"operator": "bench"}, headers=auth)
                    continue
                if phase == Phase.TAKEN_OVER.value:
                    http.post("/api/handback", headers=auth, json={
                        "operator": "bench", "error_type": "A", "note": "bench", "choice": "done"})
                    continue
                if phase in (Phase.DONE.value, Phase.ABORTED.value):
                    print(f"bench console: the trial ended ({phase})", file=sys.stderr)
                    break
                if phase not in ACTIVE_PHASES:
                    time.sleep(0.01)
                    continue
                # Alternate: a moment of motion, then one of perception (arms still), so a
                # pause that cancels an estimate does not starve the motions of pauses.
                want_motion = len(hold_ms) % 2 == 0
                if any(run_.robot.arm(n).is_busy() for n in ("g1", "g2")) != want_motion:
                    time.sleep(0.005)
                    continue
                time.sleep(float(rng.uniform(0.0, 0.2)))  # a random moment of it
                if http.get("/api/status").json()["phase"] not in ACTIVE_PHASES:
                    continue
                moving = any(run_.robot.arm(n).is_busy() for n in ("g1", "g2"))
                if moving != want_motion:
                    continue
                n_before = len(holds)
                t0 = time.perf_counter()
                r = http.post("/api/pause", json={"source": "bench"})
                t_ack = time.perf_counter()
                if r.status_code != 200 or len(holds) <= n_before:
                    raise UserError(f"pause not acknowledged: {r.status_code} {r.text}")
                t_hold, at_hold = holds[n_before]
                while http.get("/api/status").json()["phase"] != Phase.PAUSED.value:
                    if time.perf_counter() - t0 > 10.0:
                        raise UserError("the status never showed PAUSED after an acknowledged pause")
                    time.sleep(0.002)
                (paused_motion_ms if moving else paused_perception_ms).append((time.perf_counter() - t0) * 1000.0)
                time.sleep(0.3)
                with (bundle_box["bundle"].driver.lock if bundle_box["bundle"].driver is not None
                      else contextlib.nullcontext()):
                    now = poses(run_)
                dm = max(float(np.abs(now[n][i] - at_hold[n][i]).max()) for n in now for i in (0, 1))
                dj = max(abs(now[n][2] - at_hold[n][2]) for n in now)
                hold_ms.append((t_hold - t0) * 1000.0)
                ack_ms.append((t_ack - t0) * 1000.0)
                motion_m.append(dm)
                motion_jaw.append(dj)
                bar.update(1)
            bar.close()
    finally:
        server.should_exit = True
        th.join(15)
        if stand_in is not None:
            stand_in.kill()
            stand_in.wait(10)
        tmp.cleanup()

    result = {
        "pauses": len(hold_ms),
        "speed": args.speed,
        "seed": args.seed,
        "request_to_hold_ms": {"p50": _percentile(hold_ms, 50), "p99": _percentile(hold_ms, 99),
                               "max": max(hold_ms, default=math.nan)},
        "request_to_ack_ms": {"p50": _percentile(ack_ms, 50), "p99": _percentile(ack_ms, 99),
                              "max": max(ack_ms, default=math.nan)},
        "request_to_paused_status_ms": {
            "all": {"p50": _percentile(paused_motion_ms + paused_perception_ms, 50),
                    "p99": _percentile(paused_motion_ms + paused_perception_ms, 99)},
            "motion": {"n": len(paused_motion_ms), "p50": _percentile(paused_motion_ms, 50),
                       "p99": _percentile(paused_motion_ms, 99)},
            "perception": {"n": len(paused_perception_ms), "p50": _percentile(paused_perception_ms, 50),
                           "p99": _percentile(paused_perception_ms, 99)},
        },
        "target_paused_status_p99_ms": 50.0,
        "motion_after_hold_m": max(motion_m, default=math.nan),
        "jaw_motion_after_hold_rad": max(motion_jaw, default=math.nan),
        "robot": args.robot,
        "target_p99_ms": 20.0 if args.robot == "sim" else 30.0,
        "wall_s": round(time.monotonic() - t_start, 1),
    }
    h, a = result["request_to_hold_ms"], result["request_to_ack_ms"]
    print(f"{'metric':<28}{'p50':>10}{'p99':>10}{'max':>10}")
    print(f"{'request -> hold (ms)':<28}{h['p50']:>10.2f}{h['p99']:>10.2f}{h['max']:>10.2f}")
    print(f"{'request -> ack (ms)':<28}{a['p50']:>10.2f}{a['p99']:>10.2f}{a['max']:>10.2f}")
    for what, xs in (("motion", paused_motion_ms), ("perception", paused_perception_ms)):
        print(f"{'request -> PAUSED, ' + what:<28}{_percentile(xs, 50):>10.2f}{_percentile(xs, 99):>10.2f}"
              f"{max(xs, default=math.nan):>10.2f}  ({len(xs)} pauses)")
    print(f"motion after hold: {result['motion_after_hold_m']:.3g} m, jaw "
          f"{result['jaw_motion_after_hold_rad']:.3g} rad over {result['pauses']} pauses (must be 0)")
    if args.json_out:  # no pauses of a kind: null, not NaN
        write_json(args.json_out, json.loads(json.dumps(result).replace("NaN", "null")))
    ok = result["pauses"] > 0 and result["motion_after_hold_m"] == 0.0 and result["jaw_motion_after_hold_rad"] == 0.0
    return 0 if ok else 1
