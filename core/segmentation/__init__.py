"""Image segmentation: the wound (centre, surface, phantom) for the suture alignment."""

from core.segmentation.wound import (
    GeometricSegmenterConfig,
    GeometricWoundSegmenter,
    SegmentationError,
    WoundMasks,
    WoundNotElongatedError,
    WoundSegmenter,
)

__all__ = [
    "GeometricSegmenterConfig",
    "GeometricWoundSegmenter",
    "SegmentationError",
    "WoundMasks",
    "WoundNotElongatedError",
    "WoundSegmenter",
]
