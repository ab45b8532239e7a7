"""Scenario files: documented defaults, strict validation with errors that name the key."""

import dataclasses

import pytest
import yaml

from core.scenario import (
    Scenario,
    ScenarioError,
    parse_scenario,
    scenario_from_dict,
    scenario_reference,
    scenario_to_dict,
)

ISSUE_EXAMPLE = """
seed: 0                  # drives every random choice (needle pose, texture, noise)
camera: {width: 1280, height: 960, focal_px: 1600, baseline_mm: 60,
         distance_mm: 350, tilt_deg: 30}
needle: {radius_mm: 12.7, wire_diameter_mm: 0.9, specularity: 0.8}
wound:  {length_mm: 70, width_mm: 9, height_mm: 10, sutures: 6}
lighting: {intensity: 1.0}
noise: {sensor_sigma: 2.0}  # grey levels
"""


def test_empty_file_and_none_give_the_documented_defaults():
    for s in (parse_scenario(""), scenario_from_dict(None), parse_scenario("{}")):
        assert s == Scenario()
    d = Scenario()
    assert (d.camera.width, d.camera.height, d.camera.focal_px) == (1280, 960, 1600.0)
    assert (d.camera.baseline_m, d.camera.distance_m) == (0.06, 0.35)
    assert d.camera.tilt_rad == pytest.approx(0.5235987756)
    assert (d.needle.radius_m, d.needle.wire_diameter_m, d.needle.specularity) == (0.0127, 0.0009, 0.8)
    assert (d.wound.length_m, d.wound.width_m, d.wound.height_m, d.wound.sutures) == (0.07, 0.009, 0.01, 6)
    assert (d.lighting.intensity, d.noise.sensor_sigma, d.seed) == (1.0, 2.0, 0)


def test_the_issue_example_parses_to_the_defaults():
    assert parse_scenario(ISSUE_EXAMPLE) == Scenario()


def test_partial_sections_keep_other_defaults():
    s = parse_scenario("seed: 7\ncamera: {tilt_deg: 10}\nwound: {sutures: 4}\n")
    assert s.seed == 7 and s.camera.tilt_deg == 10.0 and s.wound.sutures == 4
    assert s.camera.width == 1280 and s.wound.width_mm == 9.0
    assert isinstance(s.camera.width, int) and isinstance(s.camera.tilt_deg, float)


@pytest.mark.parametrize(
    "text, key",
    [
        ("camera: {widht: 640}", "camera.widht: unknown key"),
        ("colour: red", "colour: unknown key"),
        ("camera: {distance_mm: 5}", "camera.distance_mm: must be between"),
        ("needle: {specularity: 1.5}", "needle.specularity: must be between"),
        ("wound: {sutures: 2.5}", "wound.sutures: must be an integer"),
        ("wound: {sutures: 0}", "wound.sutures: must be between"),
        ("seed: -1", "seed: must be between"),
        ("camera: {width: '640'}", "camera.width: must be an integer"),
        ("lighting: {intensity: true}", "lighting.intensity: must be a number"),
        ("noise: {sensor_sigma: .nan}", "noise.sensor_sigma: must be finite"),
        ("noise: {sensor_sigma: [1, 2]}", "noise.sensor_sigma: must be a number"),
        ("camera: 3", "camera: must be a mapping"),
        ("- a\n- b", "scenario: must be a mapping"),
    ],
)
def test_bad_values_give_errors_naming_the_key(text, key):
    with pytest.raises(ScenarioError) as err:
        parse_scenario(text)
    assert key in str(err.value)


def test_unknown_key_error_lists_the_known_keys():
    with pytest.raises(ScenarioError, match="known: baseline_mm, distance_mm, focal_px"):
        parse_scenario("camera: {foo: 1}")


def test_invalid_yaml_is_a_scenario_error():
    with pytest.raises(ScenarioError, match="not valid YAML"):
        parse_scenario("camera: {width: 640\n")


def test_integers_are_accepted_for_float_keys_and_whole_floats_for_int_keys():
    s = parse_scenario("camera: {focal_px: 1200, width: 640.0}")
    assert s.camera.focal_px == 1200.0 and s.camera.width == 640


def test_round_trip_through_plain_data_and_yaml():
    s = parse_scenario("seed: 3\nneedle: {radius_mm: 10}\nnoise: {sensor_sigma: 0}\n")
    assert scenario_from_dict(scenario_to_dict(s)) == s
    assert parse_scenario(yaml.safe_dump(scenario_to_dict(s))) == s


def test_reference_documents_every_key_with_its_default():
    ref = scenario_reference()
    for section in dataclasses.fields(Scenario):
        assert f"{section.name}:" in ref
        if section.default_factory is not dataclasses.MISSING:
            for f in dataclasses.fields(section.default_factory()):
                assert f"  {f.name}: {f.default}  # " in ref
    # The reference is itself a valid scenario (comments stripped by YAML) giving the defaults.
    assert parse_scenario(ref) == Scenario()
