"""The console on the real controller (``Controller``, perception, simulated dVRK), not FakeRun.

One slow test: approve the first suture through the API, let it move, pause and check that
the simulator's TRUE gripper poses stay put, then resume, take over and hand back.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from console.app import ConsoleConfig, create_app
from tests.test_api import AUTH, TOKEN, approval, wait_for

MOVING = ("HANDOVER", "PRE_INSERTION", "INSERTION", "THREAD_SWEEP", "EXTRACTION")


def _true_poses(run) -> np.ndarray:
    return np.stack([run.world.sim.true_cp(a).T for a in ("g1", "g2")])


@pytest.mark.slow
def approve_and_wait_for_motion(c, run, status: dict, operator: str = "dr-a") -> np.ndarray:
    """Approve the suture ``status`` shows and wait until the simulated arms really move
    (accepting a doubtful estimate on the way, as a surgeon going ahead would); returns the
    arms' true poses before the approval."""
    before = _true_poses(run)
    r = c.post("/api/approve", json=approval(status, operator=operator), headers=AUTH)
    assert r.status_code == 200, r.text
    end = time.monotonic() + 30
    while np.abs(_true_poses(run) - before).max() < 1e-3 and time.monotonic() < end:
        if c.get("/api/status").json()["phase"] == "REVIEW":
            c.post("/api/accept", json={"operator": operator}, headers=AUTH)
        time.sleep(0.05)
    assert np.abs(_true_poses(run) - before).max() >= 1e-3, "the arms did not move"
    return before


def test_real_run_approve_move_pause_resume_takeover_handback(tmp_path):
    cfg = ConsoleConfig(db_path=tmp_path / "log.db", token=TOKEN, viser_port=None,
                        allow_hosts=("testserver",), speed=4.0,
                        presence_timeout_s=600.0)  # no operator client here: the watchdog has its own tests
    t0 = time.monotonic()
    with TestClient(create_app(cfg)) as c:
        run = c.app.state.session.run
        assert type(run).__name__ == "Controller"
        # perception and the controller see the rig as its calibration has it (as in the
        # trials), not the simulated camera's exact one
        assert run.rig is run.perception.rig and run.rig.baseline_m != run.camera.rig.baseline_m
        s = wait_for(c, lambda s: s["phase"] == "AWAITING_APPROVAL", timeout=60)
        assert s["plan"]["n"] >= 1 and s["suture"] == 1
        before = _true_poses(run)
        time.sleep(0.3)
        assert np.array_equal(_true_poses(run), before)  # no motion without an approval
        approve_and_wait_for_motion(c, run, s)
        assert c.get("/api/status").json()["phase"] in MOVING

        r = c.post("/api/pause")
        assert r.status_code == 200 and r.json()["held"], r.text
        held = _true_poses(run)
        # the status that first says paused shows both arms' own PAUSED (read at the hold)
        s = wait_for(c, lambda s: s["paused"], timeout=10)
        assert all(s["robot"][a]["operating_state"] == "PAUSED" for a in ("g1", "g2")), s["robot"]
        t_sim = run.world.sim.time_s
        time.sleep(1.0)  # 4 simulated seconds at x4
        assert run.world.sim.time_s > t_sim + 1.0  # time passes ...
        assert np.array_equal(_true_poses(run), held)  # ... and nothing moves
        assert c.post("/api/approve", json=approval(s), headers=AUTH).status_code == 409

        r = c.post("/api/resume", json={"operator": "dr-a"}, headers=AUTH)
        assert r.status_code == 200 and r.json()["phase"] in MOVING, r.text
        end = time.monotonic() + 20
        while np.array_equal(_true_poses(run), held) and time.monotonic() < end:
            time.sleep(0.05)
        assert not np.array_equal(_true_poses(run), held), "no motion after resume"

        r = c.post("/api/takeover", json={"operator": "dr-a"}, headers=AUTH)
        assert r.status_code == 200 and r.json()["phase"] == "TAKEN_OVER", r.text
        taken = _true_poses(run)
        time.sleep(0.5)
        assert np.array_equal(_true_poses(run), taken)  # autonomy commands nothing now
        r = c.post("/api/handback", json={"operator": "dr-a", "error_type": "I",
                                          "note": "test", "choice": "retry"}, headers=AUTH)
        assert r.status_code == 200 and r.json()["phase"] == "AWAITING_APPROVAL", r.text
        s = wait_for(c, lambda s: s["phase"] == "AWAITING_APPROVAL" and s["plan"], timeout=20)
        time.sleep(0.3)
        assert np.array_equal(_true_poses(run), taken)  # a new approval is needed

        kinds = [r["kind"] for r in c.get("/api/events").json()["events"]]
        for k in ("console.approval", "approval", "console.pause_request", "pause", "resume",
                  "takeover", "handback"):
            assert k in kinds, (k, kinds)
    assert time.monotonic() - t0 < 90


@pytest.mark.slow
def test_3d_view_scene_cloud_is_voxel_downsampled_work_site():
    from console.scene_view import SCENE_VOXEL_M, SceneView
    from console.weights import shipped_corrections
    from core.scenario import scenario_from_dict
    from core.sim.trial import build_sim

    sc = scenario_from_dict(None)
    sim = build_sim(sc, sc.seed, corrections=shipped_corrections())
    frame = sim.camera.grab(1)[0]  # the frame perception would use
    T = sim.camera.rig.T_world_left
    P, rgb = SceneView(lambda: None, sim.camera, T, sc.camera.distance_m)._scene_cloud(frame.left, frame.right)
    assert P.dtype == np.float32 and rgb.dtype == np.uint8 and P.shape == rgb.shape
    assert 2000 < len(P) < 20000 and np.all(np.isfinite(P))
    assert np.all(np.abs(P[:, :2]) < 0.09) and np.all((P[:, 2] > -0.01) & (P[:, 2] < 0.08))
    # one point per voxel of Open3D's grid (left camera frame): any voxel-sized cube meets
    # at most 8 of its voxels, so it holds at most 8 points
    P_left = (P.astype(float) - T[:3, 3]) @ T[:3, :3]
    cells = np.floor(P_left / SCENE_VOXEL_M).astype(int)
    assert np.unique(cells, axis=0, return_counts=True)[1].max() <= 8
