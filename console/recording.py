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


async def record_loop(session: Any, feed: RecordingFeed, hz: float) -> None:
    """Feed the recorder at ``hz`` and with every log record the session publishes."""
    events = session.subscribe()
    try:
        while True:
            await asyncio.sleep(1.0 / hz)
            while not events.empty():
                msg = events.get_nowait()
                if msg.get("type") == "event":
                    r = msg["record"]
                    feed.recorder.record_event(r["kind"], {**r["data"], "seq": r["seq"]})
            await asyncio.to_thread(feed.tick)
    except asyncio.CancelledError:
        raise
    except Exception:  # noqa: BLE001 - recording never stops the console
        log.exception("recording stopped")
    finally:
        session.unsubscribe(events)
