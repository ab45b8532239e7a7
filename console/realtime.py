"""Real-time time driver: steps the simulated dVRK in its own thread at 100 Hz.

Headless trials fast-forward simulated time; the console instead lets it pass at the pace a
surgeon can watch (``speed`` simulated seconds per wall second, 1.0 = real time). The
stepping thread holds :attr:`RealTimeDriver.lock` while it steps the simulator, and every
command that touches the arms (``hold`` above all) takes the same lock, so a hold can never
interleave with a half-done step: once ``hold()`` returns no later step moves an arm.

It implements ``core.robot.TimeDriver``: ``sleep`` and ``wait_until`` block the *calling*
thread (the controller's worker thread, never the event loop) until enough simulated time
has passed on the stepping thread.

It is also a ``core.robot.StepWatch``: :meth:`RealTimeDriver.seconds_since_step` is the wall
time since the last completed tick, so a ``SimDVRK`` given this driver raises ``StaleData``
from its reads once the thread has died or stalled. A waiter (the controller's worker) gets
``StaleData`` too after ``stale_after_s`` without a tick, instead of waiting for simulated
time that no longer passes. A deliberate :meth:`RealTimeDriver.stop` is not special: the
simulator is no longer stepped, so its state ages like that of a dead thread (the console
stops the driver only at shutdown, after holding both arms).
"""

from __future__ import annotations

import math
import threading
import time
from typing import Callable

from core.robot import StaleData

RATE_HZ = 100.0
STALE_AFTER_S = 0.5  # as core.sim.dvrk.SimDVRK's default: 50 missed ticks


class RealTimeDriver:
    """``step(dt_s)`` is called every 1/``rate_hz`` wall seconds with ``dt_s = speed / rate_hz``."""

    def __init__(
        self,
        step: Callable[[float], None] | None = None,
        rate_hz: float = RATE_HZ,
        speed: float = 1.0,
        lock: threading.RLock | None = None,
        clock: Callable[[], float] | None = None,
        stale_after_s: float = STALE_AFTER_S,
    ) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be positive, got {rate_hz!r}")
        if not (math.isfinite(stale_after_s) and stale_after_s > 0):
            raise ValueError(f"stale_after_s must be positive, got {stale_after_s!r}")
        self.stale_after_s = float(stale_after_s)
        self._last_step: float | None = None  # time.monotonic() after the last tick
        self._step = step
        self._clock = clock
        self.rate_hz = rate_hz
        self.lock = lock if lock is not None else threading.RLock()
        self._cv = threading.Condition(threading.RLock())
        self._t_s = 0.0
        self._speed = 1.0
        self.speed = speed
        self._running = False
        self._thread: threading.Thread | None = None
        self.ticks = 0
        self.overruns = 0  # ticks that started late by more than one period
        self.error: BaseException | None = None

    def attach(self, step: Callable[[float], None], clock: Callable[[], float] | None = None) -> None:
        """Set what to step, and the simulator's own clock if it keeps one (it is built
        after its driver, which it is handed)."""
        self._step, self._clock = step, clock

    @property
    def speed(self) -> float:
        return self._speed

    @speed.setter
    def speed(self, factor: float) -> None:
        if not (math.isfinite(factor) and 0.05 <= factor <= 100.0):
            raise ValueError(f"speed must be between 0.05 and 100, got {factor!r}")
        self._speed = float(factor)

    # -- the stepping thread ---------------------------------------------------------------

    def start(self) -> None:
        if self._running:
            return
        if self._step is None:
            raise RuntimeError("nothing to step: attach() the simulator first")
        self._running = True
        self._last_step = time.monotonic()  # a tick is due within one period from now
        self._thread = threading.Thread(target=self._loop, name="stitch-sim-100Hz", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout_s)
            self._thread = None
        with self._cv:
            self._cv.notify_all()

    @property
    def running(self) -> bool:
        return self._running

    def seconds_since_step(self) -> float:
        """``core.robot.StepWatch``: wall seconds since the last tick; 0 before the first
        start (the simulator is still stepped on demand while it is built). After
        :meth:`stop` or a failed step it keeps growing: nothing updates the state."""
        last = self._last_step
        return 0.0 if last is None else max(0.0, time.monotonic() - last)

    def _loop(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.perf_counter()
        while self._running:
            dt = self._speed * period
            try:
                with self.lock:
                    assert self._step is not None
                    self._step(dt)
            except BaseException as exc:  # the sim is broken: stop time, waiters see it
                self.error = exc
                self._running = False
                with self._cv:
                    self._cv.notify_all()
                return
            with self._cv:
                self._t_s += dt
                self.ticks += 1
                self._last_step = time.monotonic()
                self._cv.notify_all()
            next_t += period
            lag = time.perf_counter() - next_t
            if lag > period:
                self.overruns += 1
                next_t = time.perf_counter()  # do not try to catch up in a burst
            elif lag < 0:
                time.sleep(-lag)

    # -- core.robot.TimeDriver -------------------------------------------------------------

    def now_s(self) -> float:
        if self._clock is not None:
            return self._clock()
        with self._cv:
            return self._t_s

    def sleep(self, duration_s: float) -> None:
        end = self.now_s() + max(0.0, duration_s)
        self._wait(lambda: self.now_s() >= end, None)

    def wait_until(self, done: Callable[[], bool], timeout_s: float | None = None) -> bool:
        deadline = None if timeout_s is None else self.now_s() + timeout_s
        return self._wait(done, deadline)

    def _wait(self, done: Callable[[], bool], deadline: float | None) -> bool:
        """Evaluate ``done`` after every tick (outside our locks); False on timeout or stop.

        Raises ``StaleData`` once no tick came for ``stale_after_s`` while running (a
        stalled thread: simulated deadlines would never pass), and ``RuntimeError`` when
        the stepping thread died of a failed step."""
        while True:
            if done():
                return True
            with self._cv:
                if deadline is not None and self.now_s() >= deadline:
                    return False
                if not self._running:
                    if self.error is not None:
                        raise RuntimeError("the simulator's time driver stopped") from self.error
                    return False
                age = self.seconds_since_step()
                if age > self.stale_after_s:
                    raise StaleData(f"the simulator's 100 Hz stepping has stalled: no step for "
                                    f"{age:.2f} s (limit {self.stale_after_s:.2f} s)")
                tick = self.ticks
                while self.ticks == tick and self._running:
                    self._cv.wait(0.1)
