"""The needle U-Net: shapes, padding to any image size, and that a few training steps learn."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from core.segmentation.needle_dataset import SegmentationSet  # noqa: E402
from core.segmentation.unet import (  # noqa: E402
    NEEDLE,
    UNet,
    UNetSegmenter,
    checkpoint,
    mask_iou,
    segmentation_loss,
    train_unet,
)


def _tiny_set(n=6, size=32, seed=0):
    """Grey bars (the 'needle') on a pink noisy background; targets (n, 3, size, size)."""
    rng = np.random.default_rng(seed)
    images = np.empty((n, size, size, 3), np.uint8)
    targets = np.zeros((n, 3, size, size), np.uint8)
    for i in range(n):
        img = np.clip(rng.normal([200, 110, 110], 10, (size, size, 3)), 0, 255)
        r = int(rng.integers(4, size - 8))
        img[r : r + 4, 4:-4] = 150
        targets[i, NEEDLE, r : r + 4, 4:-4] = 1
        images[i] = img.astype(np.uint8)
    return SegmentationSet(images, targets)


def test_forward_shapes_and_any_image_size():
    model = UNet(base=4, levels=2)
    x = torch.zeros(2, 3, 32, 48)
    assert model(x).shape == (2, 3, 32, 48)
    seg = UNetSegmenter(model)
    m = seg(np.zeros((37, 51, 3), np.uint8))  # padded internally, cropped back
    assert m.needle.shape == (37, 51) and m.thread.shape == (37, 51) and m.gripper.shape == (37, 51)
    assert 0.0 <= float(m.needle.min()) and float(m.needle.max()) <= 1.0
    with pytest.raises(ValueError):
        seg(np.zeros((10, 10), np.uint8))


def test_a_few_training_steps_reduce_the_loss_and_round_trip_the_weights():
    data = _tiny_set()
    torch.manual_seed(0)
    model = UNet(base=4, levels=2)
    iou0 = mask_iou(UNetSegmenter(model), data)
    losses = train_unet(model, [data], steps=60, batch=4, seed=0, lr=2e-2, crop_px=32)
    assert np.mean(losses[-5:]) < 0.75 * np.mean(losses[:5])
    seg = UNetSegmenter(model)  # a fused inference copy of the trained weights
    assert mask_iou(seg, data) > max(0.5, iou0 + 0.2)
    again = UNetSegmenter.from_state(checkpoint(model, note="test"))
    img = data.images[0]
    assert np.allclose(again(img).needle, seg(img).needle)


def test_training_is_reproducible_by_seed():
    data = _tiny_set()
    runs = []
    for _ in range(2):
        torch.manual_seed(7)  # the initial weights (the command seeds torch the same way)
        runs.append(train_unet(UNet(base=4, levels=2), [data], steps=3, batch=2, seed=7, crop_px=32))
    assert np.allclose(runs[0], runs[1])


def test_loss_is_lower_for_the_right_answer():
    t = torch.zeros(1, 3, 8, 8)
    t[0, NEEDLE, 2:4] = 1
    good = (t * 2 - 1) * 8.0
    assert segmentation_loss(good, t) < segmentation_loss(-good, t)
