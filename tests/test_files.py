"""The commands' shared file helpers: clear errors, folders created, no invalid JSON."""

import json
import math

import pytest

from console.errors import UserError
from console.files import load_scenario, write_json


def test_write_json_creates_folders_and_round_trips(tmp_path):
    out = tmp_path / "a" / "b" / "r.json"
    write_json(out, {"x": [1, 2.5]})
    assert json.loads(out.read_text()) == {"x": [1, 2.5]}
    assert not list(out.parent.glob("*.tmp"))


def test_write_json_refuses_nan_and_keeps_the_old_file(tmp_path):
    out = tmp_path / "r.json"
    write_json(out, {"ok": 1})
    with pytest.raises(UserError, match="cannot write"):
        write_json(out, {"bad": math.nan})
    assert json.loads(out.read_text()) == {"ok": 1}


def test_write_json_into_a_file_path_is_a_user_error(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(UserError, match="cannot write"):
        write_json(tmp_path / "f" / "r.json", {})


def test_load_scenario_errors_name_the_file_and_key(tmp_path):
    assert load_scenario(None).camera.width == 1280
    with pytest.raises(UserError, match="not found"):
        load_scenario(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(UserError, match="cannot read"):
        load_scenario(bad)
    bad.write_text("wound: {width_mm: -3}\n")
    with pytest.raises(UserError, match=r"bad.yaml: wound.width_mm"):
        load_scenario(bad)
