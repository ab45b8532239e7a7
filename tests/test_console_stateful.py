"""Two clients send random commands to the console on the REAL controller (hypothesis.stateful).

``console.app.build_simulated_run``: the ``Controller`` with its perception and the simulated dVRK
in real time (x8). Each example starts a fresh console; each step is one command, or two
commands sent at once from two threads (two browser tabs, a pedal and a script). After every
step:

* no server error, and the controller has not failed (no command raises inside it);
* no motion without a current approval: whenever the machine is in a subtask it holds an
  approval of this suture's plan, and while it waits for a person the true gripper poses
  (the simulator's ground truth, read only by the test) do not move;
* an acknowledged pause holds: the true poses stop at once, unless the other client's
  command was one that may move the robot again (approve, resume).

It is slow (a real controller, perception and a 100 Hz simulator per example), so it runs a
few examples of a dozen steps: marked ``slow``.
"""

from __future__ import annotations

import concurrent.futures
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, precondition, rule

from console.app import ConsoleConfig, create_app
from core.control import machine as m
from core.control.machine import Phase
from tests.test_api import AUTH, TOKEN, approval

pytestmark = pytest.mark.slow

# Phases in which nobody (neither autonomy nor a person in the simulator) moves the arms.
_STILL = frozenset({Phase.AWAITING_APPROVAL, Phase.PAUSED, Phase.FAILED, Phase.DONE, Phase.ABORTED})
_MAY_MOVE = ("approve", "resume")

# Weighted towards what keeps a trial going (ending it makes the rest of an example refusals).
COMMANDS = st.one_of(
    st.sampled_from([("approve", "shown")] * 4 + [("approve", "stale"), ("pause", None),
                     ("pause", None), ("resume", None), ("resume", None), ("takeover", None),
                     ("abort", None)]),
    st.tuples(st.just("handback"), st.tuples(st.sampled_from(("A", "T", "I", "M")),
                                              st.sampled_from(("retry", "retry", "skip", "end")))),
)


def _poses(run) -> np.ndarray:
    return np.stack([run.world.sim.true_cp(a).T for a in ("g1", "g2")])


class TwoClients(RuleBasedStateMachine):
    def __init__(self) -> None:
        super().__init__()
        tmp = Path(tempfile.mkdtemp(prefix="stitch-stateful-"))
        self.cfg = ConsoleConfig(db_path=tmp / "log.db", key_path=tmp / "log.key", token=TOKEN,
                                 viser_port=None, speed=8.0, presence_timeout_s=600.0,
                                 allow_hosts=("testserver",))
        self.stale_view = {"run_id": "stale-run", "suture": 1, "suture_hash": "0" * 64, "status_seq": 0}
        self._start()

    def _start(self) -> None:
        self.c = TestClient(create_app(self.cfg))
        self.c.__enter__()
        self.session = self.c.app.state.session
        self.run = self.session.run
        end = time.monotonic() + 90
        while self.c.get("/api/status").json()["phase"] != "AWAITING_APPROVAL":
            assert time.monotonic() < end, "the real run did not reach its first approval"
            time.sleep(0.1)

    def teardown(self) -> None:
        v = self.session.store.verify()
        self.c.__exit__(None, None, None)
        assert v.ok, v.describe()

    def _send(self, cmd: tuple) -> tuple[str, int, dict]:
        name, arg = cmd
        body: dict = {"operator": "dr-stateful"}
        headers = AUTH
        if name == "pause":
            body, headers = {"source": "pedal"}, {}
        elif name == "approve":
            s = self.c.get("/api/status").json()
            current = approval(s) if s["plan"] else {"run_id": s["run_id"], "suture": s["suture"],
                                                      "suture_hash": "ab" * 32, "status_seq": s["last_seq"]}
            body.update(current if arg == "shown" else self.stale_view)
            body["operator"] = "dr-stateful"
            self.stale_view = current  # a later 'stale' approval carries a view seen before
        elif name == "handback":
            body.update(error_type=arg[0], choice=arg[1], note="stateful")
        r = self.c.post(f"/api/{name}", json=body, headers=headers)
        assert r.status_code < 500, (name, r.status_code, r.text)
        assert r.status_code in (200, 409), (name, r.status_code, r.text)
        if name == "pause":
            assert r.status_code == 200 and r.json()["held"], r.text
        return name, r.status_code, r.json()

    def _holds(self) -> None:
        """The true poses do not move for a while (an acknowledged pause)."""
        p0 = _poses(self.run)
        time.sleep(0.3)  # 2.4 simulated seconds at x8
        assert np.array_equal(_poses(self.run), p0), "the robot moved after an acknowledged pause"

    @rule(cmd=COMMANDS)
    def one_client(self, cmd) -> None:
        name, _, _ = self._send(cmd)
        if name == "pause":
            self._holds()

    @rule(a=COMMANDS, b=COMMANDS)
    def two_clients_at_once(self, a, b) -> None:
        with concurrent.futures.ThreadPoolExecutor(2) as pool:
            ra, rb = pool.map(self._send, (a, b))
        names = (ra[0], rb[0])
        if "pause" in names and not any(n in _MAY_MOVE for n in names):
            self._holds()

    @precondition(lambda self: self.run.state.terminal)
    @rule()
    def restart_after_the_trial_ended(self) -> None:
        """A new console on the same log: it verifies and starts a new trial."""
        self.c.__exit__(None, None, None)
        self._start()
        assert not self.session.log_problem and self.session.recovered_from is None

    @precondition(lambda self: not self.run.state.terminal)
    @rule(dt=st.sampled_from((0.1, 0.5, 1.5)))
    def let_it_run(self, dt) -> None:
        time.sleep(dt)

    @invariant()
    def the_controller_has_not_failed(self) -> None:
        assert not self.session.error, self.session.error

    @invariant()
    def no_motion_without_a_current_approval(self) -> None:
        s = self.run.state
        if s.phase in m.ACTIVE:
            assert m.may_move(s), s
        p0 = _poses(self.run)
        time.sleep(0.15)
        s2 = self.run.state
        if s.phase in _STILL and s2 == s:
            assert np.array_equal(_poses(self.run), p0), f"moved while {s.phase.value}"


TwoClients.TestCase.settings = settings(
    max_examples=5, stateful_step_count=14, deadline=None,
    suppress_health_check=list(HealthCheck),
)
test_two_clients_on_the_real_controller = TwoClients.TestCase
