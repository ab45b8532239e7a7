"""The needle pipeline's configuration names are a closed set with the same JSON strings."""

from __future__ import annotations

import json
import typing

import pytest

from core.needle.pipeline import CONFIGS, ConfigName, Stage, pipeline_config


def test_configuration_names_are_an_enum_with_the_old_strings():
    assert [str(n) for n in CONFIGS] == ["stitch1", "no-ekf", "stitch2", "stitch2-replace-tip"]
    cfg = pipeline_config("no-ekf", radius_m=0.01)
    assert cfg.name is ConfigName.NO_EKF and cfg.radius_m == 0.01 and not cfg.ekf
    assert pipeline_config(ConfigName.STITCH2).n_measurements == 10
    assert json.dumps({"config": cfg.name}) == '{"config": "no-ekf"}'
    assert all(c.name is k for k, c in CONFIGS.items())
    with pytest.raises(ValueError, match="unknown needle pipeline configuration 'stitch3'"):
        pipeline_config("stitch3")


def test_stage_names_cover_what_the_bench_reports():
    assert set(typing.get_args(Stage)) >= {"locate", "segment", "stereo", "ekf", "tip_refinement"}
