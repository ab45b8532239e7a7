"""Every console run recorded as a ROS 2 bag (MCAP): the loop that feeds the recorder.

At the live-view rate it records the newest stereo pair the camera delivered, both arms'
``measured_cp`` and jaw as the arms report them, the plan and the needle estimate when they
change, and every log record the session writes (its events), through
:class:`console.recorder.RunRecorder`, which bounds rate and size. Recording is best-effort:
a failing write is logged once and recording stops; it never holds or slows the robot.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Any

from core.robot import ARM_NAMES, RobotError

log = logging.getLogger("stitch.recording")


class RecordingFeed:
    """What one pass of the loop records (called off the event loop)."""

    def __init__(self, recorder: Any, run: Any, camera: Any) -> None:
        self.recorder, self.run, self.camera = recorder, run, camera
        self._seq: int | None = None
        self._plan: str = ""
        self._needle: Any = None

    def tick(self) -> None:
        rec = self.recorder
        frame = self.camera.latest() if self.camera is not None else None
        if frame is not None and frame.seq != self._seq:
            self._seq = frame.seq
            rec.record_frame(frame.left, frame.right)
        robot = getattr(self.run, "robot", None)
        if robot is not None:
            try:
                poses = {n: robot.arm(n).measured_cp() for n in ARM_NAMES}
                jaws = {n: robot.arm(n).jaw.measured_js() for n in ARM_NAMES}
                rec.record_arms(poses, jaws)
            except RobotError:  # a stale feed: the session holds; nothing to record now
                pass
        plan = getattr(self.run, "plan", None)
        if plan is not None and plan.plan_hash != self._plan:
            self._plan = plan.plan_hash
            rec.record_plan(plan)
        needle = getattr(self.run, "needle_est", None)
        if needle is not None and needle is not self._needle:
            self._needle = needle
            rec.record_needle(needle)


def event_record(r: dict[str, Any]) -> tuple[str, dict[str, Any], float]:
    """A log record (``Record.to_dict()``) as the recorder's event, at its wall time: its data
    with the log's ``seq``, ``run_id``, run clock ``t_s`` and ``hash`` beside it (what a
    replay rebuilds the log, its metrics and its status from)."""
    data = {**r["data"], "seq": r["seq"], "run_id": r["run_id"], "t_s": r["t_s"], "hash": r["hash"]}
    return r["kind"], data, r["t_wall"]


async def record_loop(session: Any, feed: RecordingFeed, hz: float) -> None:
    """Feed the recorder at ``hz`` and with every log record of the run: those written before
    this loop started (read back from the log), then each one the session publishes."""
    events = session.subscribe()  # first, so nothing falls between the backlog and the feed
    last = 0

    def drain() -> None:
        nonlocal last
        while not events.empty():
            msg = events.get_nowait()
            if msg.get("type") == "event" and msg["record"]["seq"] > last:
                last = msg["record"]["seq"]
                feed.recorder.record_event(*event_record(msg["record"]))

    try:
        for rec in await asyncio.to_thread(session.store.records, session.run_id):
            feed.recorder.record_event(*event_record(rec.to_dict()))
            last = rec.seq
        while True:
            await asyncio.sleep(1.0 / hz)
            drain()
            await asyncio.to_thread(feed.tick)
    except asyncio.CancelledError:
        drain()  # the records of the shutdown (its hold), logged just before the loops stop
        raise
    except Exception:  # noqa: BLE001 - recording never stops the console
        log.exception("recording stopped")
    finally:
        session.unsubscribe(events)
