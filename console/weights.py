"""Reading the model weights shipped with the package (the file I/O ``core`` does not do).

``core`` turns bytes into models (``core.calibration_model.load_corrections(data)``); the
console decides where the bytes come from: the shipped package asset by default, or a file
the user names.
"""

from __future__ import annotations

from importlib import resources

from core.calibration_model import SHIPPED_WEIGHTS


def read_shipped_kinematics() -> bytes:
    """The bytes of the kinematic-calibration weights shipped in ``core/weights/``.

    Read as a package resource, so it works from a source tree, a wheel or a zip.
    """
    return resources.files("core").joinpath(SHIPPED_WEIGHTS).read_bytes()
