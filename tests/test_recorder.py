"""The run recorder's bag, read back with the independent `mcap` + `mcap-ros2-support` reader:
every topic with its ROS 2 type, monotonic stamps, the values that went in; bounds hold;
bad records write nothing."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from console.recorder import TOPICS, RecorderError, RecorderLimits, RunRecorder
from core.camera import Intrinsics, StereoRig
from core.geometry import axis_angle_to_R, make_T
from core.needle.pose import NeedleNotFound, NeedlePose, Quality
from core.robot import JointState, PoseStamped

T0 = 1_766_000_000.0
RIG = StereoRig(Intrinsics(400.0, 400.0, 159.5, 119.5, 320, 240), 0.006)


class _Plan:
    """The fields of a core.alignment.SuturePlan the recorder reads (left camera frame, m)."""

    insertion = np.array([[-0.005, 0.01 * i, 0.33] for i in range(3)])
    extraction = np.array([[0.005, 0.01 * i, 0.33] for i in range(3)])
    centreline = np.array([[0.0, -0.01, 0.33], [0.0, 0.03, 0.33]])


def _needle():
    n = np.array([0.0, 0.0, -1.0])
    c = np.array([0.01, 0.0, 0.3])
    r = 0.0127
    return NeedlePose(center=c, normal=n, radius_m=r, tip=c + [r, 0, 0], swage=c + [-r, 0, 0],
                      covariance=np.diag([1e-8] * 12 + [1e-10]), n_measurements=5, confidence=0.9,
                      quality=Quality.GOOD)


def _images(i):
    rng = np.random.default_rng(i)
    left = np.full((240, 320, 3), 60, np.uint8)
    cv2.circle(left, (100 + 5 * i, 120), 30, (220, 180, 40), -1)
    left = (left + rng.integers(0, 5, left.shape)).astype(np.uint8)
    return left, np.roll(left, -8, axis=1)


def _read(mcap_path):
    out: dict[str, list] = {}
    with open(mcap_path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            out.setdefault(channel.topic, []).append((schema.name, message.log_time, decoded))
    return out


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    folder = tmp_path_factory.mktemp("runs")
    rec = RunRecorder(folder, RIG, name="run-test", limits=RecorderLimits(image_hz=2.0, arm_hz=20.0),
                      clock=lambda: T0)
    rec.record_registration({"g1": make_T(np.eye(3), [-0.1, 0, 0.3]), "g2": make_T(np.eye(3), [0.1, 0, 0.3])}, T0)
    rec.record_event("start", {"operator": "alice"}, T0)
    recorded_frames = 0
    for i in range(20):  # 10 Hz of images and arm states for 2 s
        t = T0 + 0.1 * i
        L, R = _images(i)
        recorded_frames += rec.record_frame(L, R, t)
        T = make_T(axis_angle_to_R(np.array([0, 0, 1.0]), 0.01 * i), [0.001 * i, 0.0, -0.1])
        rec.record_arms({"g1": PoseStamped(T, t), "g2": PoseStamped(T, t)},
                        {"g1": JointState(np.array([0.1 * i]), np.zeros(1), t),
                         "g2": JointState(np.array([0.2]), np.zeros(1), t)}, t)
    rec.record_plan(_Plan(), T0 + 2.0)
    rec.record_needle(_needle(), T0 + 2.1)
    rec.record_needle(NeedleNotFound("needle hidden by the jaw"), T0 + 2.2)
    rec.record_event("pause", {"source": "operator"}, T0 + 2.3)
    path = rec.close()
    return path, recorded_frames, folder


def test_every_topic_with_its_ros2_type_and_monotonic_stamps(recording):
    path, _, folder = recording
    assert path.suffix == ".mcap" and path.parent == folder / "run-test"
    assert not (folder / "run-test.partial").exists() and path.name == "run-test.mcap"
    topics = _read(path)
    assert set(topics) == set(TOPICS)
    all_log = []
    for topic, msgs in topics.items():
        assert {s for s, _, _ in msgs} == {TOPICS[topic]}, topic
        log = [lt for _, lt, _ in msgs]
        assert all(b > a for a, b in zip(log, log[1:])), topic
        all_log += log
        if topic != "/tf_static":
            stamps = [m.header.stamp.sec + m.header.stamp.nanosec * 1e-9
                      for _, _, m in msgs if hasattr(m, "header")]
            assert all(b >= a for a, b in zip(stamps, stamps[1:])), topic
    assert len(set(all_log)) == len(all_log)


def test_recorded_values_read_back(recording):
    path, n_frames, _ = recording
    topics = _read(path)
    imgs = topics["/stereo/left/image_rect/compressed"]
    assert len(imgs) == n_frames == 4  # 2 Hz of a 10 Hz feed over 2 s
    jpg = cv2.imdecode(np.frombuffer(bytes(imgs[0][2].data), np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
    assert jpg.shape == (240, 320, 3)
    assert np.abs(jpg.astype(int) - _images(0)[0]).mean() < 3.0
    info = topics["/stereo/right/camera_info"][0][2]
    assert info.width == 320 and info.p[3] == pytest.approx(-400.0 * 0.006)
    poses = topics["/PSM1/measured_cp"]
    assert len(poses) == 20  # 10 Hz is within the 20 Hz bound
    assert poses[5][2].pose.position.x == pytest.approx(0.005)
    assert poses[5][2].header.frame_id == "PSM1_base"
    assert topics["/PSM1/jaw/measured_js"][3][2].position[0] == pytest.approx(0.3)
    tf = topics["/tf_static"][0][2].transforms
    assert [t.child_frame_id for t in tf] == ["PSM1_base", "PSM2_base"] and tf[0].header.frame_id == "camera_left"
    plan = topics["/stitch/plan"][0][2].markers
    assert [m.ns for m in plan] == ["plan/insertion", "plan/extraction", "plan/bites", "plan/centreline"]
    assert plan[0].header.frame_id == "camera_left" and len(plan[2].points) == 6
    needle = topics["/stitch/needle/pose"][0][2]
    assert needle.pose.pose.position.z == pytest.approx(0.3)
    cov = np.array(needle.pose.covariance).reshape(6, 6)
    assert np.allclose(cov, cov.T) and np.all(np.linalg.eigvalsh(cov) >= -1e-18) and cov[5, 5] > 0
    arc = topics["/stitch/needle"][0][2].markers[0]
    assert len(arc.points) == 48
    assert math.dist((arc.points[0].x, arc.points[0].y, arc.points[0].z), (0.01 + 0.0127, 0.0, 0.3)) < 1e-9
    events = [json.loads(m.data) for _, _, m in topics["/stitch/events"]]
    assert [e["kind"] for e in events] == ["start", "needle_not_found", "pause"]
    assert events[1]["reason"] == "needle hidden by the jaw"


def test_size_bound_stops_images_and_says_so(tmp_path):
    rec = RunRecorder(tmp_path, RIG, name="small", limits=RecorderLimits(max_bytes=30_000, image_hz=100.0))
    kept = [rec.record_frame(*_images(i), T0 + i) for i in range(10)]
    path = rec.close()
    assert kept[0] and not all(kept)
    assert rec.bytes < 30_000 + 2 * 40_000  # at most one pair past the bound
    events = [json.loads(m.data) for _, _, m in _read(path)["/stitch/events"]]
    assert events == [{"t": T0 + kept.index(False), "kind": "recording", "images": "stopped",
                       "reason": "bag reached 30000 bytes"}]


def test_bad_records_write_nothing(tmp_path):
    rec = RunRecorder(tmp_path, RIG, name="bad")
    with pytest.raises(RecorderError, match="left image is \\(240, 300, 3\\)"):
        rec.record_frame(np.zeros((240, 300, 3), np.uint8), np.zeros((240, 320, 3), np.uint8), T0)
    with pytest.raises(RecorderError, match="finite"):
        rec.record_arms({"g1": PoseStamped(np.full((4, 4), np.nan), T0)}, {}, T0)
    with pytest.raises(RecorderError, match="finite"):
        rec.record_event("x", {"v": float("nan")}, T0)
    assert rec.bytes == 0 and sum(rec.counts.values()) == 0
    rec.close()
    with pytest.raises(RecorderError, match="exists already"):
        RunRecorder(tmp_path, RIG, name="bad")
    with pytest.raises(RecorderError, match="closed"):
        rec.record_event("late", {}, T0)


def test_replay_reads_the_recording_back(recording, capsys):
    from console.cli import main
    from console.replay import open_recording

    path, n_frames, _ = recording
    rec = open_recording(path)
    try:
        assert rec.n_images == n_frames and len(rec.plans) == 1 and len(rec.needles) == 1
        assert rec.t0_s == pytest.approx(T0) and rec.t1_s == pytest.approx(T0 + 2.3, abs=1e-6)
        assert rec.arm_pose("g1", T0 + 0.55)[0, 3] == pytest.approx(0.005)  # the 0.5 s record
        assert rec.arm_pose("g1", T0 - 1.0) is None
        np.testing.assert_allclose(rec.registration["g2"][:3, 3], [0.1, 0, 0.3])
        left, right = rec.image_pair(T0 + 0.75)  # the pair recorded at 0.5 s
        assert np.abs(left.astype(int) - _images(5)[0]).mean() < 3.0 and right.shape == left.shape
        np.testing.assert_allclose(rec.plans[0][1]["plan/insertion"], _Plan.insertion)
    finally:
        rec.close()
    assert main(["replay", str(path), "--summary"]) == 0
    out = capsys.readouterr().out
    assert "4 stereo pairs, 1 plans, 1 needle estimates, 3 events" in out and "pause" in out


def test_replay_refuses_what_is_not_a_recording(tmp_path, capsys):
    from console.cli import main

    (tmp_path / "x.mcap").write_bytes(b"not a bag")
    assert main(["replay", str(tmp_path / "x.mcap"), "--summary"]) == 2
    assert "cannot read the recording" in capsys.readouterr().err
