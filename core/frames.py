"""Stereo frames as every camera source delivers them (simulator, DDS topics, bags, folders)."""

from __future__ import annotations

from dataclasses import dataclass

from core.geometry import Array


class StaleFrames(Exception):
    """The camera stopped delivering: no frame is newer than the source allows."""


@dataclass(frozen=True)
class StereoFrame:
    """One rectified stereo pair: ``left`` / ``right`` (H, W, 3) uint8 RGB, taken at ``t_s``
    (the source's clock, seconds); ``seq`` counts the source's frames."""

    left: Array
    right: Array
    t_s: float = 0.0
    seq: int = 0
