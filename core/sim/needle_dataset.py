"""The U-Net's training data, rendered by the simulator (the paper painted needles with UV
paint; the renderer's label image is the mask, exactly, with no paint to wear off).

Each scene draws a scenario (needle size, camera distance and baseline, light, needle shine)
and a suturing pose of a kind drawn from ``kinds`` (``core.sim.trial_poses``: by default the
four drawn by hand, held and partly hidden by a jaw, hovering at handover, facing the camera,
turned away, and the three a trial makes, at its pre-insertion, extraction and handover
estimates), with the thread always in view from the swage.
A few scenes have no needle, so "nothing there" is learnt too. One render gives, for both
views, samples at the two scales the segmenter runs at:

* ``fine``: full-resolution crops (``crop_px`` square) around the needle, jittered, plus one
  crop anywhere else (gripper, thread, wound edges: the things not to call needle);
* ``coarse``: the whole image downscaled 4x, where the wire is about one pixel wide, labelled
  by the share of each 4x4 block the needle covers.

Pure: numpy arrays out, randomness from the passed generator.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from core.scenario import Scenario
from core.sim.needle_poses import SceneRanges, random_scenario
from core.sim.render import add_sensor_noise, render_clean
from core.sim.scene import Label
from core.sim.trial_poses import ALL_POSE_KINDS, posed_scene
from core.sim.world import rig_from_camera

# Bump when render_dataset's output changes for the same arguments (labels, crops, scenes):
# `stitch train needle-unet --data-cache` keys its cache on it.
DATASET_VERSION = 2  # 2: the trial's own poses in the mix (``kinds``)
COARSE_SCALE = 4
_NO_NEEDLE_SHARE = 0.05
_COARSE_COVER = 0.3  # share of a 4x4 block the needle must cover to be labelled needle

TRAIN_RANGES = SceneRanges(radius_mm=(9.0, 17.0), lighting=(0.7, 1.3), wire_diameter_mm=(0.6, 1.1))
# Held out: sizes and light outside the training ranges (and the wire at its default).
HELD_OUT_RANGES = {
    "in_distribution": TRAIN_RANGES,
    "small_needle_dim_light": SceneRanges(radius_mm=(8.0, 9.0), lighting=(0.6, 0.7)),
    "large_needle_bright_light": SceneRanges(radius_mm=(17.0, 18.0), lighting=(1.3, 1.4)),
}


@dataclass(frozen=True)
class SegmentationSet:
    """Images (M, H, W, 3) uint8 RGB and targets (M, 3, H, W) uint8 (needle, thread, gripper)."""

    images: NDArray[np.uint8]
    targets: NDArray[np.uint8]

    def __len__(self) -> int:
        return len(self.images)


def _targets(labels: NDArray[np.uint8]) -> NDArray[np.uint8]:
    return np.stack([labels == Label.NEEDLE, labels == Label.THREAD, labels == Label.GRIPPER]).astype(np.uint8)


def _crop_origin(centre: tuple[int, int], size: int, shape: tuple[int, int]) -> tuple[int, int]:
    h, w = shape
    v0 = int(np.clip(centre[0] - size // 2, 0, h - size))
    u0 = int(np.clip(centre[1] - size // 2, 0, w - size))
    return v0, u0


def fine_crops(
    image: NDArray[np.uint8], labels: NDArray[np.uint8], size: int, rng: np.random.Generator
) -> list[tuple[NDArray[np.uint8], NDArray[np.uint8]]]:
    """Two full-resolution crops: one on a random needle pixel (if any), one anywhere."""
    h, w = labels.shape
    out = []
    ys, xs = np.nonzero(labels == Label.NEEDLE)
    centres = []
    if len(ys):
        k = int(rng.integers(len(ys)))
        centres.append((ys[k] + int(rng.integers(-size // 4, size // 4 + 1)),
                        xs[k] + int(rng.integers(-size // 4, size // 4 + 1))))
    centres.append((int(rng.integers(0, h)), int(rng.integers(0, w))))
    t = _targets(labels)
    for c in centres:
        v0, u0 = _crop_origin(c, size, (h, w))
        out.append((image[v0 : v0 + size, u0 : u0 + size], t[:, v0 : v0 + size, u0 : u0 + size]))
    return out


def coarse_sample(
    image: NDArray[np.uint8], labels: NDArray[np.uint8]
) -> tuple[NDArray[np.uint8], NDArray[np.uint8]]:
    """The whole image downscaled ``COARSE_SCALE`` times, with block-coverage labels."""
    h, w = labels.shape
    size = (w // COARSE_SCALE, h // COARSE_SCALE)
    small = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    t = _targets(labels).astype(np.float32)
    cover = np.stack([cv2.resize(c, size, interpolation=cv2.INTER_AREA) for c in t])
    return small, (cover >= _COARSE_COVER).astype(np.uint8)


def render_scene_samples(
    base: Scenario, ranges: SceneRanges, rng: np.random.Generator, crop_px: int,
    kinds: tuple[str, ...] = ALL_POSE_KINDS,
) -> tuple[list, list]:
    """(fine samples, coarse samples) of one random scene, both stereo views."""
    scenario = random_scenario(base, ranges, rng)
    rig = rig_from_camera(scenario.camera)
    scene = posed_scene(scenario, rig, kinds[int(rng.integers(len(kinds)))], rng).scene
    if rng.random() < _NO_NEEDLE_SHARE:
        scene = dataclasses.replace(scene, needle=None)
    clean = render_clean(rig, scene)
    pair = add_sensor_noise(clean, float(rng.uniform(0.5, 4.0)), rng)
    fine, coarse = [], []
    for image, labels in ((pair.left, pair.truth.labels_left), (pair.right, pair.truth.labels_right)):
        fine.extend(fine_crops(image, labels, crop_px, rng))
        coarse.append(coarse_sample(image, labels))
    return fine, coarse


def _stack(samples: list) -> SegmentationSet:
    return SegmentationSet(np.stack([s[0] for s in samples]), np.stack([s[1] for s in samples]))


def render_dataset(
    n_scenes: int,
    rng: np.random.Generator,
    ranges: SceneRanges = TRAIN_RANGES,
    crop_px: int = 192,
    base: Scenario | None = None,
    progress=None,
    kinds: tuple[str, ...] = ALL_POSE_KINDS,
) -> tuple[SegmentationSet, SegmentationSet]:
    """(fine, coarse) sets from ``n_scenes`` rendered scenes, poses drawn from ``kinds``;
    ``progress(1)`` after each."""
    base = base or Scenario()
    fine, coarse = [], []
    for _ in range(n_scenes):
        f, c = render_scene_samples(base, ranges, rng, crop_px, kinds)
        fine.extend(f)
        coarse.extend(c)
        if progress is not None:
            progress(1)
    return _stack(fine), _stack(coarse)
