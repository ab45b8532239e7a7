"""Command-line options shared by several `stitch` commands (parsed and checked once)."""

from __future__ import annotations

import argparse
import dataclasses
import math
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from core.control.controller import ControllerConfig

GRASP_TOL_HELP = ("grasp tolerance in mm (default 2): an estimate whose 3-sigma tip uncertainty exceeds it "
                  "goes to the surgeon's review; the handover's two views must agree within it")


def grasp_tol_mm(text: str) -> float:
    """``--grasp-tol-mm``: a finite tolerance > 0 (mm), for ``ControllerConfig.grasp_tol_m``."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(v) and v > 0.0):
        raise argparse.ArgumentTypeError(f"must be a finite number of mm > 0, got {text!r}")
    return v


def with_grasp_tol(controller: "ControllerConfig", grasp_tol_m: float | None) -> "ControllerConfig":
    """The method's controller configuration with ``--grasp-tol-mm`` applied (None: as it is)."""
    return controller if grasp_tol_m is None else dataclasses.replace(controller, grasp_tol_m=grasp_tol_m)
