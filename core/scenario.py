"""Scenario: the user's description of a simulated setup, parsed strictly.

A scenario file is YAML; every key is optional and has the documented default. Unknown keys,
wrong types and impossible values raise :class:`ScenarioError` naming the key, e.g.
``camera.distance_mm: must be between 100 and 1000, got 5``. Values are in the units people
use (mm, degrees); the ``*_m`` / ``*_rad`` properties give the SI values the code uses.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

import yaml


class ScenarioError(ValueError):
    """A scenario that cannot be used; the message names the offending key."""


def _f(default: float, lo: float, hi: float, doc: str) -> Any:
    return field(default=default, metadata={"min": lo, "max": hi, "doc": doc})


@dataclass(frozen=True)
class CameraConfig:
    width: int = _f(1280, 64, 4096, "image width, px")
    height: int = _f(960, 48, 4096, "image height, px")
    focal_px: float = _f(1600.0, 100.0, 20000.0, "focal length, px (fx = fy)")
    baseline_mm: float = _f(60.0, 5.0, 300.0, "stereo baseline, mm")
    distance_mm: float = _f(350.0, 100.0, 1000.0, "left camera to wound centre along its axis, mm")
    tilt_deg: float = _f(30.0, 0.0, 75.0, "optical axis from the pad normal, degrees (0 = straight down)")

    @property
    def baseline_m(self) -> float:
        return self.baseline_mm / 1000.0

    @property
    def distance_m(self) -> float:
        return self.distance_mm / 1000.0

    @property
    def tilt_rad(self) -> float:
        return math.radians(self.tilt_deg)


@dataclass(frozen=True)
class NeedleConfig:
    radius_mm: float = _f(12.7, 3.0, 30.0, "needle circle radius, mm")
    wire_diameter_mm: float = _f(0.9, 0.2, 2.0, "needle wire diameter, mm")
    specularity: float = _f(0.8, 0.0, 1.0, "strength of the needle's specular highlights, 0-1")

    @property
    def radius_m(self) -> float:
        return self.radius_mm / 1000.0

    @property
    def wire_diameter_m(self) -> float:
        return self.wire_diameter_mm / 1000.0


@dataclass(frozen=True)
class WoundConfig:
    length_mm: float = _f(70.0, 10.0, 200.0, "wound ridge length, mm")
    width_mm: float = _f(9.0, 2.0, 30.0, "wound ridge width W, mm")
    height_mm: float = _f(10.0, 2.0, 30.0, "wound ridge height H above the pad, mm")
    sutures: int = _f(6, 1, 20, "number of planned sutures n")

    @property
    def length_m(self) -> float:
        return self.length_mm / 1000.0

    @property
    def width_m(self) -> float:
        return self.width_mm / 1000.0

    @property
    def height_m(self) -> float:
        return self.height_mm / 1000.0


@dataclass(frozen=True)
class LightingConfig:
    intensity: float = _f(1.0, 0.05, 5.0, "light intensity multiplier")


@dataclass(frozen=True)
class NoiseConfig:
    sensor_sigma: float = _f(2.0, 0.0, 50.0, "Gaussian sensor noise, grey levels (0-255)")


@dataclass(frozen=True)
class ErrorsConfig:
    """The errors a real setup has that the controller is not told about (magnitudes; each
    trial draws the directions and signs from its seed, ``core.sim.errors``). Defaults and
    their sources are listed in ``core.sim.errors``; ``ErrorsConfig.off()`` is an exact world."""

    handeye_mm: float = _f(0.5, 0.0, 20.0, "camera-to-arm (hand-eye) registration error per arm, translation, mm")
    handeye_deg: float = _f(0.1, 0.0, 10.0, "camera-to-arm registration error per arm, rotation about the arm's base (RCM), degrees")
    needle_radius_mm: float = _f(0.2, 0.0, 3.0, "|true - nominal| needle radius (perception is told the nominal), mm")
    stereo_baseline_pct: float = _f(0.3, 0.0, 10.0, "stereo calibration: baseline error, % of the baseline")
    stereo_rot_deg: float = _f(0.02, 0.0, 1.0, "stereo calibration: rotation error about the cameras' vertical axis, degrees")
    stereo_rect_px: float = _f(0.3, 0.0, 5.0, "stereo calibration: rectification residual (vertical row offset), px")
    slip_grasp_deg: float = _f(1.0, 0.0, 30.0, "needle turning in the jaw when it closes (1 sigma), degrees")
    slip_load_deg: float = _f(1.0, 0.0, 30.0, "needle turning in g1's jaw under tissue load at insertion (1 sigma), degrees")
    tissue_shift_mm: float = _f(0.5, 0.0, 10.0, "tissue displacement after each cinch (later sites move), mm")

    @classmethod
    def off(cls) -> "ErrorsConfig":
        """No error anywhere: the controller is told the simulator's exact values."""
        return cls(**{f.name: 0.0 for f in dataclasses.fields(cls)})


@dataclass(frozen=True)
class Scenario:
    seed: int = _f(0, 0, 2**31 - 1, "drives every random choice (needle pose, texture, noise)")
    camera: CameraConfig = field(default_factory=CameraConfig)
    needle: NeedleConfig = field(default_factory=NeedleConfig)
    wound: WoundConfig = field(default_factory=WoundConfig)
    lighting: LightingConfig = field(default_factory=LightingConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)
    errors: ErrorsConfig = field(default_factory=ErrorsConfig)


def _build(cls: type, data: Any, path: str) -> Any:
    if not isinstance(data, Mapping):
        raise ScenarioError(f"{path or 'scenario'}: must be a mapping, got {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(map(str, data)) - set(fields))
    if unknown:
        where = f"{path}." if path else ""
        raise ScenarioError(
            f"{where}{unknown[0]}: unknown key (known: {', '.join(sorted(fields))})"
        )
    kwargs: dict[str, Any] = {}
    for name, value in data.items():
        f = fields[name]
        key = f"{path}.{name}" if path else name
        if f.default_factory is not dataclasses.MISSING:  # a nested section
            kwargs[name] = _build(f.default_factory().__class__, value, key)
            continue
        kwargs[name] = _scalar(f, value, key)
    return cls(**kwargs)


def _scalar(f: dataclasses.Field, value: Any, key: str) -> Any:
    want_int = isinstance(f.default, int) and not isinstance(f.default, bool)
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        kind = "an integer" if want_int else "a number"
        raise ScenarioError(f"{key}: must be {kind}, got {value!r}")
    if want_int and not float(value).is_integer():
        raise ScenarioError(f"{key}: must be an integer, got {value!r}")
    if not math.isfinite(value):
        raise ScenarioError(f"{key}: must be finite, got {value!r}")
    lo, hi = f.metadata["min"], f.metadata["max"]
    if not lo <= value <= hi:
        raise ScenarioError(f"{key}: must be between {lo} and {hi}, got {value!r}")
    return int(value) if want_int else float(value)


def scenario_from_dict(data: Mapping[str, Any] | None) -> Scenario:
    """Validate a parsed mapping (``None`` = all defaults) into a :class:`Scenario`."""
    return _build(Scenario, {} if data is None else data, "")


def parse_scenario(text: str) -> Scenario:
    """Parse and validate scenario YAML text."""
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ScenarioError(f"scenario is not valid YAML: {exc}") from exc
    return scenario_from_dict(data)


def scenario_to_dict(s: Scenario) -> dict[str, Any]:
    """The scenario as plain data (round-trips through :func:`scenario_from_dict`)."""
    return dataclasses.asdict(s)


def scenario_reference() -> str:
    """A commented YAML listing of every key with its default, range and meaning (for docs)."""
    lines: list[str] = []

    def walk(cls: type, indent: str) -> None:
        for f in dataclasses.fields(cls):
            if f.default_factory is not dataclasses.MISSING:
                lines.append(f"{indent}{f.name}:")
                walk(f.default_factory().__class__, indent + "  ")
            else:
                m = f.metadata
                lines.append(
                    f"{indent}{f.name}: {f.default}  # {m['doc']} [{m['min']}..{m['max']}]"
                )

    walk(Scenario, "")
    return "\n".join(lines) + "\n"
