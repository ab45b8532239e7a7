"""Test doubles for the console tests: a fast run driven by the real state machine.

``FakeRun`` stands in for ``core.control.controller.Controller`` where a test needs the console's
behaviour (API, auth, gates, watchdog) without perception and the simulator: the phases,
commands and events all come from ``core.control.machine`` (the real transition table); only
the subtasks are replaced by a counter and the robot by one coordinate that moves while a
subtask runs. It records every motion with whether the machine allowed it.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from core.control import machine as m
from core.events import event


@dataclass(frozen=True)
class FakePlan:
    n: int
    insertion: np.ndarray
    extraction: np.ndarray
    centreline: np.ndarray


class FakeRun:
    def __init__(self, n_sutures: int = 2, ticks_per_subtask: int = 3, tick_s: float = 0.1,
                 plan_hash: str = "ab" * 32, step_delay_s: float = 0.0,
                 frozen: m.MachineState | None = None) -> None:
        """``frozen``: start in that state and never step out of it (a test puts the console
        in any phase and looks only at what commands do)."""
        self.state = frozen or m.MachineState(n_sutures=n_sutures)
        self.frozen = frozen is not None
        self.t = 0.0
        self.tick_s = tick_s
        self.ticks_per_subtask = ticks_per_subtask
        self.plan_hash = plan_hash
        self.step_delay_s = step_delay_s
        self.held = False
        self.pending_pause: str | None = None
        self.pauses = 0  # as the controller: a resume clears requests made while it held
        self.position = 0.0
        self.motions: list[tuple[float, bool]] = []  # (monotonic time, allowed by may_move)
        self.on_move: Callable[[m.MachineState], None] | None = None
        self._ticks = 0
        self._lock = threading.Lock()
        ys = np.linspace(-0.02, 0.02, n_sutures)
        self.plan = FakePlan(
            n_sutures,
            np.column_stack([np.full(n_sutures, -0.0045), ys, np.full(n_sutures, 0.005)]),
            np.column_stack([np.full(n_sutures, 0.0045), ys, np.full(n_sutures, 0.005)]),
            np.array([[0.0, -0.035, 0.01], [0.0, 0.035, 0.01]]),
        )

    @property
    def finished(self) -> bool:
        return self.state.terminal

    def hash_for(self, suture: int) -> str:
        """Each suture's own plan hash (what an approval names)."""
        return f"{suture:02x}" * 32

    def hold(self) -> None:
        """The arms hold (``Bimanual.hold``); the machine is not asked to pause."""
        with self._lock:
            self.held = True

    # thread-safe, immediate
    def request_pause(self, source: str) -> None:
        with self._lock:
            self.held = True
            self.pending_pause = source
            self.pauses += 1

    def arm_states(self) -> dict[str, str]:
        """The arms' operating states read now (``Controller.arm_states``)."""
        with self._lock:
            return {g: "PAUSED" if self.held else "ENABLED" for g in ("g1", "g2")}

    def step(self):
        if self.step_delay_s:
            time.sleep(self.step_delay_s)
        if self.frozen:
            return []
        self.t += self.tick_s
        s, t = self.state, self.t
        with self._lock:
            pending, self.pending_pause = self.pending_pause, None
        if pending is not None and s.phase is not m.Phase.PAUSED and not s.terminal:
            self.state, ev = m.apply(s, m.Pause(pending), t)
            return ev
        if s.phase is m.Phase.IDLE:
            self.state, ev = m.start(s, t)
            return [event(t, "trial_start", config="fake", seed=0, n_sutures=s.n_sutures), *ev]
        if s.phase is m.Phase.PLANNING:
            hashes = tuple(self.hash_for(i) for i in range(1, s.n_sutures + 1))
            self.state, ev = m.plan_ready(s, self.plan_hash, hashes, t)
            return ev
        if s.phase in m.ACTIVE:
            allowed = m.may_move(s)
            if self.on_move is not None:
                self.on_move(s)
            with self._lock:  # the arm moves only if not held, checked atomically
                if self.held:
                    return []
                self.position += 0.001
                self.motions.append((time.monotonic(), allowed))
            self._ticks += 1
            if self._ticks >= self.ticks_per_subtask:
                self._ticks = 0
                phase = s.phase
                self.state, ev = m.subtask_done(s, t)
                out = [event(t, "subtask", name=phase.value, suture=s.suture, outcome="ok",
                             duration_s=self.tick_s * self.ticks_per_subtask), *ev]
                if phase is m.Phase.EXTRACTION:
                    out.insert(1, event(t, "suture_done", index=s.suture, success=True,
                                        closed=True, duration_s=1.0))
                if self.state.phase is m.Phase.DONE:
                    out.append(event(t, "trial_end", sutures=s.n_sutures, reason="done"))
                return out
        return []

    def submit(self, cmd):
        pauses = self.pauses
        self.state, ev = m.apply(self.state, cmd, self.t)
        if isinstance(cmd, (m.Pause, m.TakeOver, m.Abort)):
            with self._lock:  # the machine now holds by itself: the request is served
                self.pending_pause = None
        if isinstance(cmd, (m.Approve, m.Resume)) and self.state.phase is not m.Phase.PAUSED:
            with self._lock:
                if self.pauses == pauses:  # asked for while held: served by that hold
                    self.pending_pause, self.held = None, False
        return ev

    def status(self):
        s = self.state
        return {
            "phase": s.phase,
            "suture": s.suture,
            "n_sutures": s.n_sutures,
            "plan_hash": s.plan_hash,
            "suture_hash": s.suture_hash,
            "plan": self.plan if s.plan_hash else None,
            "pause_source": s.pause_source,
            "robot": {g: {"operating_state": "PAUSED" if self.held else "ENABLED",
                          "position_left_m": [self.position, 0.0, 0.0]} for g in ("g1", "g2")},
        }

    def moved_since(self, t_monotonic: float) -> int:
        return sum(1 for tm, _ in self.motions if tm > t_monotonic)


def fake_bundle(run: FakeRun):
    from console.app import RunBundle

    return RunBundle(run=run, hold=run.hold, sim_time=lambda: run.t)
