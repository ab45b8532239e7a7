"""The simulator's task world over DDS: the wire form, RemoteWorld against a WorldServer
serving the simulator's SimWorld (two DDS participants on loopback), timeouts and repeats."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest

from console.backends import world_wire as wire
from console.backends.dds import LOOPBACK_CONFIG, DdsLink
from console.backends.dds_world import RemoteWorld, RemoteWorldError, WorldServer
from core.control.machine import Phase
from core.control.ports import StaleWorld, SubtaskReport
from core.control.subtasks import Move, Step, SubtaskPlan
from core.geometry import make_T
from tests.test_dds_robot import _domain

os.environ.setdefault("CYCLONEDDS_URI", LOOPBACK_CONFIG)


def _sub() -> SubtaskPlan:
    T = make_T(np.eye(3), [0.01, -0.02, 0.12])
    steps = (Step("approach", (Move("g2", T), Move("g2", jaw_rad=0.5))),
             Step("grasp", (Move("g2", jaw_rad=0.0),), "grasp", "g2"),
             Step("release", (Move("g1", jaw_rad=0.5),), "release", "g1"),
             Step("pull", (Move("g1", T, path=True),)))
    return SubtaskPlan(Phase.HANDOVER, 1, steps, np.array([0.001, 0.002, 0.1]), 0.03,
                       {"pivot_tool": np.array([0.0, 0.001, 0.002, 1.0])})


def test_wire_round_trips_plans_steps_reports_and_estimates_exactly():
    sub = _sub()
    back = wire.decode_subtask(wire.loads(wire.dumps(wire.encode_subtask(sub)), "t"))
    assert back.phase is sub.phase and back.suture == sub.suture and back.pull_m == sub.pull_m
    for a, b in zip(sub.steps, back.steps, strict=True):
        assert (a.name, a.event, a.arm) == (b.name, b.event, b.arm)
        for ma, mb in zip(a.moves, b.moves, strict=True):
            assert ma.arm == mb.arm and ma.jaw_rad == mb.jaw_rad and ma.path == mb.path
            assert (ma.T_left_tool is None) == (mb.T_left_tool is None)
            if ma.T_left_tool is not None:
                assert np.array_equal(ma.T_left_tool, mb.T_left_tool)  # bit for bit
    assert np.array_equal(back.info["pivot_tool"], sub.info["pivot_tool"])
    r = SubtaskReport(("I", "insertion: the needle fell out"), {"height_err_mm": 0.25}, None)
    assert wire.decode_report(wire.loads(wire.dumps(wire.encode_report(r)), "t")) == r


@pytest.mark.parametrize("text, field", [
    ('{"phase": "X", "suture": 1, "steps": [], "pivot_left": null, "pull_m": 0, "info": {}}', "not a valid Phase"),
    ('{"phase": "HANDOVER", "suture": 1, "steps": [{"name": "a", "moves": [{"arm": "g3", "T_left_tool": null, '
     '"jaw_rad": 0.1, "path": false}], "event": "", "arm": ""}], "pivot_left": null, "pull_m": 0, "info": {}}',
     "unknown arm"),
    ('{"phase": "HANDOVER", "suture": 1, "steps": [{"name": "a", "moves": [{"arm": "g1", "T_left_tool": [[1, 0], [0, 1]], '
     '"jaw_rad": null, "path": false}], "event": "", "arm": ""}], "pivot_left": null, "pull_m": 0, "info": {}}',
     "shape"),
    ('{"phase": "HANDOVER", "suture": 1, "steps": []}', "missing 'info'"),
    ('[1, 2]', "expected a JSON object"),
    ('{"phase": ', "not JSON"),
])
def test_bad_wire_messages_are_one_clear_error(text, field):
    with pytest.raises(wire.WireError, match=field):
        wire.decode_subtask(wire.loads(text, "sub"))


def test_a_world_nobody_serves_is_stale_within_its_timeout():
    with DdsLink(_domain()) as link:
        world = RemoteWorld(link, teleop=None, timeout_s=0.6, resend_s=0.2)
        t0 = time.monotonic()
        with pytest.raises(StaleWorld, match="did not answer 'begin' within 0.6 s"):
            world.begin(Phase.HANDOVER, 1, _sub())
        assert 0.55 < time.monotonic() - t0 < 2.0
        assert world.hello(0.3) is None


@pytest.fixture()
def served():
    """A SimWorld of the simulator (build_sim) served on one participant, called from another."""
    from core.scenario import scenario_from_dict
    from core.sim.trial import build_sim

    scenario = scenario_from_dict(None)
    sim = build_sim(scenario, scenario.seed, corrections=None)
    domain = _domain()
    server_link, client_link = DdsLink(domain), DdsLink(domain)
    lines: list[str] = []
    server = WorldServer(server_link, sim.world, threading.Lock(), lambda: sim.world.rig.T_left_world,
                         log=lines.append, info={"n_sutures": scenario.wound.sutures})
    server.start()
    world = RemoteWorld(client_link, teleop=None, timeout_s=3.0, resend_s=0.5)
    try:
        assert world.hello(20.0) == {"n_sutures": scenario.wound.sutures, "world": "SimWorld"}
        yield sim, server, world, lines
    finally:
        server.close()
        client_link.close()
        server_link.close()


def test_remote_world_reports_what_the_served_physics_decided(served):
    sim, server, world, lines = served
    local = sim.world
    sub = _sub()
    world.begin(Phase.HANDOVER, 1, sub)
    assert local._rec is not None and local._rec.phase is Phase.HANDOVER  # it began over there
    for step in sub.steps:
        world.after_step(step)
    report = world.finish()
    # g2 closed its jaw far from the needle and g1 let go: the physics says the needle dropped
    assert report.failure is not None and report.failure[0] == "M" and "dropped" in report.failure[1]
    assert local.state.holder == "pad"
    assert lines and wire.loads(lines[-1].split(" ", 2)[2], "log")["failure"] == list(report.failure)
    assert server.handled == 1 + len(sub.steps) + 1 + 1  # hello, begin, the steps, finish
    with pytest.raises(RemoteWorldError, match="finish before begin"):
        world.finish()  # a world error is an error, not silence
    deadline = time.monotonic() + 3.0
    while world._view is None and time.monotonic() < deadline:
        time.sleep(0.05)
    v = world._view
    assert v is not None and v.needle_holder == local.state.holder
    T_left_g1 = local.rig.T_left_world @ sim.dvrk.true_T_world_tool("g1")
    np.testing.assert_allclose(v.gripper_poses_world["g1"], T_left_g1, atol=1e-9)  # in the left camera frame


def test_a_call_repeated_after_no_answer_is_done_once(served):
    sim, server, world, _ = served
    sub = _sub()
    world.begin(Phase.HANDOVER, 1, sub)
    server.close()  # the world stops answering (its requests wait in its queue)
    with pytest.raises(StaleWorld):
        world.after_step(sub.steps[1])  # g2's grasp
    before = server.handled
    server.start()  # it answers again: the queued request, then the repeat from its record
    world.after_step(sub.steps[1])
    time.sleep(0.3)
    assert server.handled == before + 1  # the grasp happened once in the world
    world.after_step(sub.steps[2])  # g1 lets go
    assert server.handled == before + 2


def test_the_console_picks_the_stand_ins_world_only_where_one_answers():
    from console.backends.dds_robot import DdsRobot, DdsRobotConfig
    from console.dds_run import DdsOptions, TeleopWorld, _task_world
    from console.errors import UserError

    with pytest.raises(ValueError, match="task_world must be one of auto, sim, real"):
        DdsOptions(task_world="maybe")
    domain = _domain()
    with DdsLink(domain) as link:  # a domain where no simulator serves a world (as a real dVRK's)
        dvrk = DdsRobot(link, DdsRobotConfig(domain_id=domain))
        world, info, workspace = _task_world(dvrk, None, DdsOptions(domain_id=domain, world_probe_s=0.3), 6)
        assert type(world) is TeleopWorld and info == {"world": "real"} and workspace is None
        world, info, workspace = _task_world(dvrk, None, DdsOptions(domain_id=domain, task_world="real"), 6)
        assert type(world) is TeleopWorld and workspace is None
        with pytest.raises(UserError, match="no simulator's task world answered on /stitch_sim/world/request"):
            _task_world(dvrk, None, DdsOptions(domain_id=domain, task_world="sim", connect_timeout_s=0.5), 6)


def test_the_stand_ins_world_tells_its_arms_reach_and_must_simulate_the_same_sutures():
    """The controller plans regrasps against the reach the stand-in's arms have; a stand-in
    simulating another wound is refused before anything moves."""
    from console.backends import world_wire as wire
    from console.backends.dds_robot import DdsRobot, DdsRobotConfig
    from console.dds_run import DdsOptions, _task_world
    from console.errors import UserError
    from core.scenario import scenario_from_dict
    from core.sim.trial import build_sim, trial_workspace

    scenario = scenario_from_dict(None)
    sim = build_sim(scenario, scenario.seed, corrections=None)
    domain = _domain()
    server_link, client_link = DdsLink(domain), DdsLink(domain)
    server = WorldServer(server_link, sim.world, threading.Lock(), lambda: sim.world.rig.T_left_world,
                         log=lambda _l: None, info={"n_sutures": 6, "seed": 3,
                                                    "workspace": wire.encode_workspace(trial_workspace())})
    server.start()
    try:
        dvrk = DdsRobot(client_link, DdsRobotConfig(domain_id=domain))
        opts = DdsOptions(domain_id=domain, task_world="sim", connect_timeout_s=20.0)
        world, info, workspace = _task_world(dvrk, None, opts, 6)
        assert type(world).__name__ == "RemoteWorld" and info == {"world": "sim-dvrk", "world_seed": 3}
        assert workspace == trial_workspace()
        with pytest.raises(UserError, match="the stand-in simulates 6 sutures, this console's scenario 4"):
            _task_world(dvrk, None, opts, 4)
    finally:
        server.close()
        client_link.close()
        server_link.close()


def test_a_workspace_on_the_wire_is_checked():
    from console.backends import world_wire as wire
    from core.sim.trial import trial_workspace

    d = wire.encode_workspace(trial_workspace())
    assert wire.decode_workspace(wire.loads(wire.dumps(d), "hello")) == trial_workspace()
    with pytest.raises(wire.WireError, match="boxes for g1 and g2"):
        wire.decode_workspace({"g1": d["g1"]})
    with pytest.raises(wire.WireError, match="lo must lie below hi"):
        wire.decode_workspace({**d, "g2": {"lo": d["g2"]["hi"], "hi": d["g2"]["lo"]}})
    with pytest.raises(wire.WireError, match=r"g1.lo: shape"):
        wire.decode_workspace({**d, "g1": {"lo": [0, 0], "hi": d["g1"]["hi"]}})


def test_a_workspace_file_for_a_real_dvrk_is_read_and_checked(tmp_path):
    import json

    from console.backends import world_wire as wire
    from console.backends.dds_robot import load_workspace
    from core.sim.trial import trial_workspace

    good = tmp_path / "workspace.json"
    good.write_text(json.dumps(wire.encode_workspace(trial_workspace())))
    assert load_workspace(good) == trial_workspace()
    with pytest.raises(ValueError, match="workspace file not found"):
        load_workspace(tmp_path / "none.json")
    bad = tmp_path / "bad.json"
    for text, why in (("{", "cannot read the workspace"), ('{"g1": {}}', "boxes for g1 and g2"),
                      (json.dumps({"g1": {"lo": [0, 0, 0], "hi": [1, 1, 1]},
                                   "g2": {"lo": [0, 0, "x"], "hi": [1, 1, 1]}}), "workspace.g2.lo: not an array"),
                      (json.dumps({"g1": {"lo": [0, 0, 0], "hi": [1, 1, 1]},
                                   "g2": {"lo": [0, 0, -1e999], "hi": [1, 1, 1]}}), "workspace.g2: lo and hi must be finite")):
        bad.write_text(text)
        with pytest.raises(ValueError, match=why):
            load_workspace(bad)
