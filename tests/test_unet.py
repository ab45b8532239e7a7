"""The needle U-Net: shapes, padding to any image size, and that a few training steps learn."""

import io
import pickle

import numpy as np
import pytest
import torch

from console.errors import UserError
from console.weights import load_needle_segmenter, read_shipped_unet
from core.sim.needle_dataset import SegmentationSet
from core.segmentation.unet import (
    NEEDLE,
    WEIGHTS_PATH,
    UNet,
    UNetSegmenter,
    checkpoint,
    load_unet,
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


def _saved(state) -> bytes:
    buf = io.BytesIO()
    torch.save(state, buf)
    return buf.getvalue()


def test_load_unet_round_trips_the_saved_bytes():
    torch.manual_seed(1)
    model = UNet(base=4, levels=2)
    img = _tiny_set(n=1).images[0]
    again = load_unet(_saved(checkpoint(model, note="test", iou={"a": 0.5})))
    assert np.allclose(again(img).needle, UNetSegmenter(model)(img).needle)


class _RunsCode:
    def __reduce__(self):
        return (print, ("this must never run",))


@pytest.mark.parametrize("data", [
    b"",
    b"not a torch file at all",
    pickle.dumps({"config": {}, "state_dict": _RunsCode()}),
], ids=["empty", "text", "pickled-code"])
def test_load_unet_refuses_damaged_or_code_carrying_files_in_one_line(data, capsys):
    with pytest.raises(ValueError) as info:
        load_unet(data)
    why = str(info.value)
    assert "\n" not in why and "weights_only" not in why and len(why) < 220, why
    assert "this must never run" not in capsys.readouterr().out


def test_load_unet_refuses_a_foreign_or_mismatched_checkpoint():
    with pytest.raises(ValueError, match="no config and state_dict"):
        load_unet(_saved({"arms": {}}))
    state = checkpoint(UNet(base=4, levels=2))
    state["config"]["base"] = 8  # tensors of the wrong shape for the network
    with pytest.raises(ValueError, match="damaged"):
        load_unet(_saved(state))


def test_shipped_weights_read_as_a_resource_and_load_safely(tmp_path):
    data = read_shipped_unet()
    assert data == WEIGHTS_PATH.read_bytes()
    assert isinstance(load_unet(data), UNetSegmenter)
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"junk")
    with pytest.raises(UserError, match="bad.pt"):
        load_needle_segmenter(bad)
    with pytest.raises(UserError, match="not found"):
        load_needle_segmenter(tmp_path / "missing.pt")


def test_the_frozen_segmenter_gives_the_eager_networks_output_on_any_size_and_thread():
    from concurrent.futures import ThreadPoolExecutor

    from core.segmentation.unet import _fused

    torch.manual_seed(3)
    model = UNet(base=4, levels=2).eval()
    seg = UNetSegmenter(model)
    assert isinstance(seg.model, torch.jit.ScriptModule)
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (h, w, 3), dtype=np.uint8) for h, w in ((37, 51), (64, 64), (20, 90))]
    eager = _fused(model)
    with ThreadPoolExecutor(2) as pool:
        masks = list(pool.map(seg, images * 2))
    for img, m in zip(images * 2, masks):
        h, w = img.shape[:2]
        x = torch.from_numpy(img).permute(2, 0, 1)[None].float()
        x = torch.nn.functional.pad(x, (0, (-w) % 4, 0, (-h) % 4), mode="replicate")
        with torch.no_grad():
            want = torch.sigmoid(eager(x))[0, 0, :h, :w].numpy()
        assert np.allclose(m.needle, want, atol=1e-5)


def test_a_run_keeps_oneDNNs_compiled_shapes_unless_the_environment_says_otherwise(monkeypatch):
    """Loading the segmenter raises oneDNN's primitive cache (one shape per needle crop would
    otherwise be compiled again within a trial) and keeps a capacity the user set."""
    import os

    from console.weights import ONEDNN_CACHE_CAPACITY, ONEDNN_CACHE_ENV

    monkeypatch.delenv(ONEDNN_CACHE_ENV, raising=False)
    load_needle_segmenter()
    assert os.environ[ONEDNN_CACHE_ENV] == ONEDNN_CACHE_CAPACITY
    monkeypatch.setenv(ONEDNN_CACHE_ENV, "100")
    load_needle_segmenter()
    assert os.environ[ONEDNN_CACHE_ENV] == "100"
