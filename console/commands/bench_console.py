"""`stitch bench console`: pause request -> hold latency, and motion after the hold.

The whole console runs in this process (uvicorn in a thread, the controller on the
simulated dVRK with the real-time driver). The bench approves each suture over the API and,
at random moments of a subtask (an arm moving, or the controller estimating the needle with
the arms still), sends ``POST /api/pause`` (no token, as a bystander would), until it has
``--pauses`` pauses of each kind (motion, perception): a trial that ends first is followed
by a new run (a fresh console on the next seed's scenario). It measures:

* **request -> hold**: from just before the request is sent to the moment both arms have
  been held (``Controller.request_pause`` returned: the arms are PAUSED under the
  simulator's lock, so no later simulator tick can move them);
* **request -> acknowledged**: until the HTTP reply (the pause is in the durable log);
* **request -> PAUSED in status**: until ``GET /api/status`` first shows the phase PAUSED
  (polled every few ms), for pauses during motion and during perception;
* **request -> machine PAUSED**: until the status's ``machine_phase`` is PAUSED (the
  controller's state machine reached its safe point: the motion cut short, the estimate
  cancelled), for each kind;
* **motion after hold**: the largest change of either arm's measured and true tool pose
  and jaw angle between the hold and 0.3 s later; it must be exactly 0.

Then it resumes and waits for the next random moment. The exit status is non-zero if
anything moved after a hold, or a request -> PAUSED in status p99 (motion or perception)
exceeds the 50 ms target; the machine's own PAUSED is reported beside it.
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
TARGET_PAUSED_P99_MS = 50.0  # request -> PAUSED in /api/status (issue #10's acceptance)


def register(add) -> None:
    p = add("bench", "console", "pause request -> hold latency (p50/p99) and motion after hold")
    p.add_argument("--pauses", type=int, default=50,
                   help="pauses to time of each kind, motion and perception (default 50)")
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

    tmp = tempfile.TemporaryDirectory(prefix="stitch-bench-console-")
    token = secrets.token_urlsafe(12)
    auth = {"Authorization": f"Bearer {token}"}

    def timed_build(build_robot):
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
        return build

    class Console:
        """One console on a fresh run (trial ``k``: the scenario of seed ``--seed + k``)."""

        def __init__(self, k: int) -> None:
            folder = Path(tmp.name) / f"run{k}"
            folder.mkdir()
            self.stand_in = None
            if args.robot == "dds":
                self.stand_in, build_robot = _dds_stand_in(folder, args.seed + k)
            else:
                build_robot = build_simulated_run
            scenario = dataclasses.replace(scenario_from_dict(None), seed=args.seed + k)
            config = ConsoleConfig(db_path=folder / "bench.db", key_path=folder / "bench.key",
                                   token=token, scenario=scenario,
                                   viser_port=None, speed=args.speed, presence_timeout_s=3600.0,
                                   build_run=timed_build(build_robot))
            with socket.socket() as s:
                s.bind(("127.0.0.1", 0))
                port = s.getsockname()[1]
            self.server = uvicorn.Server(uvicorn.Config(create_app(config), host="127.0.0.1", port=port,
                                                        log_level="warning"))
            self.thread = threading.Thread(target=self.server.run, name="console", daemon=True)
            self.thread.start()
            self.base = f"http://127.0.0.1:{port}"
            t0 = time.monotonic()
            while not self.server.started:
                if not self.thread.is_alive() or time.monotonic() - t0 > 120:
                    self.close()
                    raise UserError("the console did not start")
                time.sleep(0.05)
            self.run = bundle_box["bundle"].run

        def close(self) -> None:
            self.server.should_exit = True
            self.thread.join(15)
            if self.stand_in is not None:
                self.stand_in.kill()
                self.stand_in.wait(10)

    rng = np.random.default_rng(args.seed)
    hold_ms: list[float] = []
    ack_ms: list[float] = []
    motion_m: list[float] = []
    motion_jaw: list[float] = []
    paused_ms: dict[str, list[float]] = {"motion": [], "perception": []}  # request -> PAUSED in status
    machine_ms: dict[str, list[float]] = {"motion": [], "perception": []}  # request -> machine_phase PAUSED
    t_start = time.monotonic()

    def pause_trial(http, run_) -> str:
        """Pause one trial at random moments until there are enough pauses of each kind; returns
        the phase it ended in ('' while it has not: enough pauses, or out of time)."""
        while min(len(v) for v in paused_ms.values()) < args.pauses:
            if time.monotonic() - t_start > args.max_wall_s:
                return ""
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
                return phase
            if phase not in ACTIVE_PHASES:
                time.sleep(0.01)
                continue
            # The kind with fewer pauses so far: a moment of motion, or one of perception (arms
            # still), so a pause that cancels an estimate does not starve the motions of pauses.
            kind = min(("motion", "perception"), key=lambda k: len(paused_ms[k]))
            want_motion = kind == "motion"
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
            t_status = None
            while True:
                s = http.get("/api/status").json()
                t = time.perf_counter()
                if t_status is None and s["phase"] == Phase.PAUSED.value:
                    t_status = t
                if s["machine_phase"] == Phase.PAUSED.value:
                    t_status = t if t_status is None else t_status
                    break
                if t - t0 > 10.0:
                    raise UserError("the machine never reached PAUSED after an acknowledged pause")
                time.sleep(0.002)
            paused_ms[kind].append((t_status - t0) * 1000.0)
            machine_ms[kind].append((t - t0) * 1000.0)
            time.sleep(0.3)
            with (bundle_box["bundle"].driver.lock if bundle_box["bundle"].driver is not None
                  else contextlib.nullcontext()):
                now = poses(run_)
            motion_m.append(max(float(np.abs(now[n][i] - at_hold[n][i]).max()) for n in now for i in (0, 1)))
            motion_jaw.append(max(abs(now[n][2] - at_hold[n][2]) for n in now))
            hold_ms.append((t_hold - t0) * 1000.0)
            ack_ms.append((t_ack - t0) * 1000.0)
            bar.update(1)
        return ""

    runs = 0
    print(f"bench console: starting the console on the simulator (x{args.speed:g})...", file=sys.stderr)
    console = Console(runs)
    try:
        bar = tqdm(total=2 * args.pauses, desc="pauses", file=sys.stderr)
        while min(len(v) for v in paused_ms.values()) < args.pauses:
            if time.monotonic() - t_start > args.max_wall_s:
                print("bench console: wall-time limit reached", file=sys.stderr)
                break
            with httpx.Client(base_url=console.base, timeout=30.0) as http:
                ended = pause_trial(http, console.run)
            if ended:  # the trial ended before enough pauses: a new run
                console.close()
                runs += 1
                print(f"bench console: the trial ended ({ended}); new run {runs}", file=sys.stderr)
                console = Console(runs)
        bar.close()
    finally:
        console.close()
        tmp.cleanup()

    def summary(xs: list[float]) -> dict:
        return {"n": len(xs), "p50": _percentile(xs, 50), "p99": _percentile(xs, 99), "max": max(xs, default=math.nan)}

    result = {
        "pauses": len(hold_ms),
        "runs": runs + 1,
        "speed": args.speed,
        "seed": args.seed,
        "request_to_hold_ms": summary(hold_ms),
        "request_to_ack_ms": summary(ack_ms),
        "request_to_paused_status_ms": {
            "all": summary(paused_ms["motion"] + paused_ms["perception"]),
            **{k: summary(v) for k, v in paused_ms.items()},
        },
        "request_to_machine_paused_ms": {k: summary(v) for k, v in machine_ms.items()},
        "target_paused_status_p99_ms": TARGET_PAUSED_P99_MS,
        "motion_after_hold_m": max(motion_m, default=math.nan),
        "jaw_motion_after_hold_rad": max(motion_jaw, default=math.nan),
        "robot": args.robot,
        "target_p99_ms": 20.0 if args.robot == "sim" else 30.0,
        "wall_s": round(time.monotonic() - t_start, 1),
    }
    h, a = result["request_to_hold_ms"], result["request_to_ack_ms"]
    print(f"{'metric':<34}{'p50':>10}{'p99':>10}{'max':>10}")
    print(f"{'request -> hold (ms)':<34}{h['p50']:>10.2f}{h['p99']:>10.2f}{h['max']:>10.2f}")
    print(f"{'request -> ack (ms)':<34}{a['p50']:>10.2f}{a['p99']:>10.2f}{a['max']:>10.2f}")
    for label, table in (("PAUSED", paused_ms), ("machine PAUSED", machine_ms)):
        for what, xs in table.items():
            print(f"{f'request -> {label}, {what}':<34}{_percentile(xs, 50):>10.2f}{_percentile(xs, 99):>10.2f}"
                  f"{max(xs, default=math.nan):>10.2f}  ({len(xs)} pauses)")
    print(f"motion after hold: {result['motion_after_hold_m']:.3g} m, jaw "
          f"{result['jaw_motion_after_hold_rad']:.3g} rad over {result['pauses']} pauses in {runs + 1} runs "
          "(must be 0)")
    if args.json_out:  # no pauses of a kind: null, not NaN
        write_json(args.json_out, json.loads(json.dumps(result).replace("NaN", "null")))
    still = result["pauses"] > 0 and result["motion_after_hold_m"] == 0.0 and result["jaw_motion_after_hold_rad"] == 0.0
    slow = [k for k in ("motion", "perception")
            if not _percentile(paused_ms[k], 99) <= TARGET_PAUSED_P99_MS]  # (NaN: none timed, not met)
    short = [k for k in ("motion", "perception") if len(paused_ms[k]) < args.pauses]
    if slow:
        print(f"bench console: request -> PAUSED p99 over {TARGET_PAUSED_P99_MS:g} ms ({', '.join(slow)})",
              file=sys.stderr)
    if short:
        print(f"bench console: fewer than {args.pauses} pauses of {', '.join(short)}", file=sys.stderr)
    return 0 if still and not slow and not short else 1

