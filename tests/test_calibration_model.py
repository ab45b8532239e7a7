"""The learned kinematic correction: history resampling, inversion, shipped weights, training."""

import numpy as np
import pytest

from console.weights import read_shipped_kinematics
from core import calibration_model as cm
from core.geometry import axis_angle_to_R, make_T
from core.robot import PSM
from core.sim.calibration_data import simulated_calibration_data
from core.sim.dvrk import SimDVRK


def constant_model(error6, arm="g1"):
    """A correction whose GRU output is ignored: it always predicts ``error6`` (mm, deg)."""
    H = cm.HIDDEN
    return cm.KinematicCorrection(
        arm=arm,
        centre=np.zeros(3),
        W_ih=np.zeros((3 * H, 6)),
        W_hh=np.zeros((3 * H, H)),
        b_ih=np.zeros(3 * H),
        b_hh=np.zeros(3 * H),
        W_out=np.zeros((6, H)),
        b_out=np.asarray(error6, float),
        meta={},
    )


def test_history_resamples_the_path_every_spacing():
    h = cm.CommandHistory(np.zeros(3), spacing=0.001, length=4)
    h.extend_to([0.0025, 0.0, 0.0])
    h.extend_to([0.0025, 0.0025, 0.0])
    W = h.window()
    assert W.shape == (5, 3)
    np.testing.assert_allclose(W[-1], [0.0025, 0.0025, 0.0])
    # samples every 1 mm of path length, across the corner; the last 4 are kept
    np.testing.assert_allclose(
        W[:4], [[0.002, 0, 0], [0.0025, 0.0005, 0], [0.0025, 0.0015, 0], [0.0025, 0.0025, 0]]
    )
    steps = np.linalg.norm(np.diff(W[:4], axis=0), axis=1)
    assert np.all(steps <= 0.001 + 1e-12)
    h.extend_to(h.end)  # no motion, no new samples
    np.testing.assert_array_equal(h.window(), W)


def test_command_for_inverts_the_predicted_error():
    model = constant_model([1.0, -2.0, 0.5, 0.3, 0.0, -0.2])
    window = np.zeros((cm.K_HIST + 1, 3))
    T_star = make_T(axis_angle_to_R([0, 1.0, 0], 0.4), [0.01, 0.02, -0.15])
    T_cmd = model.command_for(window, T_star)
    np.testing.assert_allclose(T_cmd[:3, 3], T_star[:3, 3] - [0.001, -0.002, 0.0005])
    np.testing.assert_allclose(model.estimate_true(window, T_cmd), T_star, atol=1e-12)


def test_corrected_arm_conforms_and_checks_the_arm_name():
    sim = SimDVRK(np.random.default_rng(0))
    arm = cm.CorrectedPSM(sim.psms["g1"], constant_model(np.zeros(6)))
    assert isinstance(arm, PSM) and arm.name == "g1"
    with pytest.raises(ValueError, match="g2"):
        cm.CorrectedPSM(sim.psms["g1"], constant_model(np.zeros(6), arm="g2"))
    raw = sim.robot(np.eye(4))
    robot = cm.corrected_robot(raw, {n: constant_model(np.zeros(6), arm=n) for n in ("g1", "g2")})
    assert isinstance(robot.g2, cm.CorrectedPSM) and robot.g2.inner is raw.g2
    np.testing.assert_array_equal(robot.T_left_base("g1"), raw.T_left_base("g1"))


def held_out_errors(name, correction, n, seed):
    """Position errors (mm) after n held-out moves, raw and corrected, same goals."""
    out = []
    for corrected in (False, True):
        sim = SimDVRK(np.random.default_rng(seed), tick_s=0.05)
        sim.ready()
        arm = cm.CorrectedPSM(sim.psms[name], correction) if corrected else sim.psms[name]
        goals = cm.calibration_goals(
            np.random.default_rng([seed, 1]), n, sim.psms[name].measured_cp().T,
            sim.workspace_centre(name),
        )
        err = []
        for goal in goals:
            assert arm.move_cp(goal).wait()
            err.append(np.linalg.norm(sim.true_cp(name).position - goal[:3, 3]) * 1000)
        out.append(np.array(err))
    return out


@pytest.mark.parametrize("name", ["g1", "g2"])
def test_shipped_weights_reduce_the_error_on_held_out_motions(name):
    corrections = cm.load_corrections(read_shipped_kinematics())
    raw, corrected = held_out_errors(name, corrections[name], n=80, seed=77)
    assert np.median(raw) > 1.5
    assert np.median(corrected) < 0.8
    assert np.median(corrected) < 0.3 * np.median(raw)


def test_console_reads_the_shipped_weights_core_only_parses_bytes():
    data = read_shipped_kinematics()
    assert isinstance(data, bytes) and len(data) > 1000
    from_bytes = cm.load_corrections(data)
    assert set(from_bytes) == {"g1", "g2"}
    with pytest.raises(TypeError):
        cm.load_corrections()  # core reads no files: the caller passes the bytes


def test_corrected_measured_cp_estimates_the_true_pose():
    corr = cm.load_corrections(read_shipped_kinematics())["g1"]
    sim = SimDVRK(np.random.default_rng(5))
    sim.ready()
    arm = cm.CorrectedPSM(sim.psms["g1"], corr)
    goal = arm.measured_cp().T.copy()
    goal[:3, 3] += [0.004, -0.006, 0.003]
    assert arm.move_cp(goal).wait()
    true = sim.true_cp("g1").position
    est_err = np.linalg.norm(arm.measured_cp().position - true)
    raw_err = np.linalg.norm(sim.psms["g1"].measured_cp().position - true)
    assert est_err < 0.001 and est_err < 0.5 * raw_err


def test_a_few_training_steps_on_tiny_data_reduce_the_loss_and_round_trip():
    data, centre = simulated_calibration_data("g1", 120, seed=3)
    assert data.windows.shape == (120, cm.K_HIST + 1, 3) and data.errors.shape == (120, 6)
    losses = []
    model = cm.train_correction(
        "g1", data, centre, seed=0, epochs=8, batch=32, lr=1e-2,
        progress=lambda e, loss: losses.append(loss),
    )
    assert losses[-1] < 0.5 * losses[0]
    pred = model.predict(data.windows[0], data.commands[0])
    assert pred.shape == (6,) and np.all(np.isfinite(pred))
    again = cm.load_corrections(cm.save_corrections({"g1": model}, {"note": "test"}))["g1"]
    np.testing.assert_allclose(again.predict(data.windows[0], data.commands[0]), pred, atol=1e-5)
    good = cm.save_corrections({"g1": model}, {"note": "test"})
    for bad in (_not_stitch_blob(), _foreign_pickle(), b"not a zip file", good[: len(good) // 2], b""):
        with pytest.raises(ValueError, match="weights") as info:
            cm.load_corrections(bad)
        why = str(info.value)
        assert "\n" not in why and "weights_only" not in why and len(why) < 200, why


def _foreign_pickle():
    import datetime
    import io

    import torch

    buf = io.BytesIO()
    torch.save({"format": cm.FORMAT, "when": datetime.datetime(2026, 1, 1)}, buf)
    return buf.getvalue()


def _not_stitch_blob():
    import io

    import torch

    buf = io.BytesIO()
    torch.save({"format": "other"}, buf)
    return buf.getvalue()


def test_numpy_inference_matches_torch_gru():
    import torch

    corr = cm.load_corrections(read_shipped_kinematics())["g1"]
    rng = np.random.default_rng(0)
    window = corr.centre + np.cumsum(rng.normal(0, 0.001, (cm.K_HIST + 1, 3)), axis=0)
    c = window[-1] + rng.normal(0, 0.003, 3)
    gru = torch.nn.GRU(6, cm.HIDDEN, batch_first=True)
    state = corr.to_state()
    gru.load_state_dict({k: torch.tensor(state[k]) for k in gru.state_dict()})
    with torch.no_grad():
        _, h = gru(torch.tensor(cm.features(window, c, corr.centre)[None], dtype=torch.float32))
    want = corr.W_out @ h[0, 0].double().numpy() + corr.b_out
    np.testing.assert_allclose(corr.predict(window, c), want, atol=1e-4)


def test_corrected_servo_path_stays_on_the_desired_line():
    corr = cm.load_corrections(read_shipped_kinematics())["g1"]
    devs = []
    for corrected in (False, True):
        sim = SimDVRK(np.random.default_rng(9))
        sim.ready()
        arm = cm.CorrectedPSM(sim.psms["g1"], corr) if corrected else sim.psms["g1"]
        T0 = sim.psms["g1"].measured_cp().T
        arm.move_cp(T0).wait()
        d = np.array([0.0, 0.6, -0.8])
        worst = 0.0
        for k in range(1, 121):  # 12 mm at 10 mm/s, one setpoint per tick
            goal = T0.copy()
            goal[:3, 3] += d * 0.0001 * k
            arm.servo_cp(goal)
            sim.driver.sleep(sim.tick_s)
            p = sim.true_cp("g1").position - T0[:3, 3]
            worst = max(worst, float(np.linalg.norm(p - (p @ d) * d)))
        devs.append(worst)
    raw, corrected = devs
    assert corrected < 0.8e-3 and corrected < 0.5 * raw
