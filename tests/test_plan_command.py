"""`stitch plan --left --right --calib`: the user's own images, end to end on a rendered pair
written the way `stitch render` writes it, and clear errors for bad files."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from console.cli import main
from console.commands.plan import render_scenario
from console.commands.render import rig_yaml
from core.scenario import Scenario


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """left.png, right.png and rig.yaml of the default scenario (clear view): the folder, the
    rig and the rendered pair (its ``truth``); shared with the bag tests."""
    d = tmp_path_factory.mktemp("pair")
    sc = Scenario()
    rig, _, pair = render_scenario(sc, sc.seed, clear_view=True)
    cv2.imwrite(str(d / "left.png"), cv2.cvtColor(pair.left, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(d / "right.png"), cv2.cvtColor(pair.right, cv2.COLOR_RGB2BGR))
    (d / "rig.yaml").write_text(rig_yaml(rig))
    return d, rig, pair


def _args(d, *extra):
    return ["plan", "--left", str(d / "left.png"), "--right", str(d / "right.png"),
            "--calib", str(d / "rig.yaml"), *extra]


def test_plan_from_image_files_matches_the_rendered_truth(rendered, tmp_path, capsys):
    d, _, pair = rendered
    truth = pair.truth.plan
    out = tmp_path / "out"
    assert main(_args(d, "--sutures", "6", "--depth-range", "250", "450", "--out", str(out))) == 0
    printed = capsys.readouterr().out
    assert "suture plan" in printed and "(6 sutures" in printed
    plan = json.loads((out / "plan.json").read_text())
    err = np.linalg.norm(np.vstack([np.subtract(plan["insertion"], truth.insertion),
                                    np.subtract(plan["extraction"], truth.extraction)]), axis=1)
    assert np.median(err) < 0.001 and err.max() < 0.002
    assert cv2.imread(str(out / "overlay.png")).shape == cv2.imread(str(d / "left.png")).shape


def test_plan_from_ros_camera_info_pair_with_default_depth_range(rendered, tmp_path, capsys):
    d, _, pair = rendered
    truth = pair.truth.plan
    ros = tmp_path / "ros"
    assert main(["calib", "--opencv", str(d / "rig.yaml"), "--ros-out", str(ros)]) == 0
    out = tmp_path / "out"
    assert main(["plan", "--left", str(d / "left.png"), "--right", str(d / "right.png"),
                 "--calib", str(ros / "left.yaml"), "--ros-right", str(ros / "right.yaml"),
                 "--sutures", "4", "--out", str(out)]) == 0
    plan = json.loads((out / "plan.json").read_text())
    assert plan["n"] == 4
    assert plan["length_m"] == pytest.approx(Scenario().wound.length_m, abs=0.0015)


def test_plan_from_images_reports_bad_input_clearly(rendered, tmp_path, capsys):
    d, _, _ = rendered

    def err(*argv):
        assert main(list(argv)) == 2
        return capsys.readouterr().err

    missing = tmp_path / "nope.png"
    assert "left image not found" in err("plan", "--left", str(missing), "--right", str(d / "right.png"),
                                         "--calib", str(d / "rig.yaml"))
    junk = tmp_path / "junk.png"
    junk.write_text("not an image")
    assert "cannot read the right image" in err("plan", "--left", str(d / "left.png"), "--right", str(junk),
                                                "--calib", str(d / "rig.yaml"))
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), cv2.imread(str(d / "left.png"))[::2, ::2])
    msg = err("plan", "--left", str(small), "--right", str(d / "right.png"), "--calib", str(d / "rig.yaml"))
    assert "but the calibration is for 1280x" in msg and "640x" in msg
    bad = tmp_path / "bad.yaml"
    bad.write_text("%YAML:1.0\n---\nimage_width: 10\n")
    assert str(bad) in err("plan", "--left", str(d / "left.png"), "--right", str(d / "right.png"),
                           "--calib", str(bad))
    assert "calibration file not found" in err(*_args(d)[:-1], str(tmp_path / "none.yaml"))
    assert "needs all of --left, --right and --calib" in err("plan", "--left", str(d / "left.png"))
    assert "--depth-range" in err(*_args(d, "--depth-range", "400", "300"))
    assert "--sutures" in err(*_args(d, "--sutures", "0"))
    assert "not with --left" in err(*_args(d, "--clear-view"))
