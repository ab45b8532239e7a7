"""Reading the model weights shipped with the package (the file I/O ``core`` does not do).

``core`` turns bytes into models (``core.calibration_model.load_corrections(data)``); the
console decides where the bytes come from: the shipped package asset by default, or a file
the user names.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

from console.errors import UserError
from core.calibration_model import SHIPPED_WEIGHTS

NEEDLE_UNET = "segmentation/weights/needle_unet.pt"  # package resource in ``core``
# oneDNN compiles each convolution for each input shape it meets (~6 ms a U-Net call here)
# and keeps 1024 of them, about 50 of the U-Net's shapes: a run meeting more (100 bench
# scenes of needles of every size) compiled evicted shapes again. 8192 keep them (no
# measurable memory; within one trial, 56 shapes, no measurable change). Read when oneDNN
# makes its first primitive: set before that.
ONEDNN_CACHE_ENV, ONEDNN_CACHE_CAPACITY = "ONEDNN_PRIMITIVE_CACHE_CAPACITY", "8192"


def keep_onednn_shapes() -> None:
    """Raise oneDNN's primitive cache to :data:`ONEDNN_CACHE_CAPACITY` unless the environment
    sets it; effective only before this process's first oneDNN primitive (and inherited by
    the worker processes it starts)."""
    os.environ.setdefault(ONEDNN_CACHE_ENV, ONEDNN_CACHE_CAPACITY)


def read_shipped_kinematics() -> bytes:
    """The bytes of the kinematic-calibration weights shipped in ``core/weights/``.

    Read as a package resource, so it works from a source tree, a wheel or a zip.
    """
    return resources.files("core").joinpath(SHIPPED_WEIGHTS).read_bytes()


def read_shipped_unet() -> bytes:
    """The bytes of the needle U-Net weights shipped in ``core/segmentation/weights/``.

    For ``core.segmentation.unet.load_unet``; read as a package resource like the above.
    Raises FileNotFoundError if the package was built without them.
    """
    return resources.files("core").joinpath(NEEDLE_UNET).read_bytes()


def load_needle_segmenter(path: Path | None = None):
    """The needle U-Net segmenter from ``path`` (default: the shipped weights).

    A missing, unreadable, damaged or foreign file is a UserError naming it; nothing in the
    file is executed (``core.segmentation.unet.load_unet`` reads tensors and plain data only).
    Calls :func:`keep_onednn_shapes` first (the load traces the network: often oneDNN's
    first use in a process).
    """
    keep_onednn_shapes()
    from core.segmentation.unet import load_unet

    name = "the shipped needle U-Net weights" if path is None else str(path)
    try:
        data = read_shipped_unet() if path is None else Path(path).read_bytes()
    except FileNotFoundError:
        raise UserError(f"{name}: not found; run `stitch train needle-unet` first") from None
    except OSError as exc:
        raise UserError(f"{name}: cannot read ({exc.strerror or exc})") from None
    try:
        return load_unet(data)
    except ValueError as exc:
        raise UserError(f"{name}: {exc}") from None


def shipped_corrections() -> dict:
    """The shipped kinematic corrections of g1 and g2 (``core.calibration_model``)."""
    from core.calibration_model import load_corrections

    return load_corrections(read_shipped_kinematics())
