"""The needle segmentation U-Net (Ronneberger et al., 2015), small enough for a CPU.

Three output channels, per-pixel logits: the needle; the suture thread, which marks the
swage end; and the grippers, which tell where the needle is hidden rather than ended (see
``core.needle.endpoints``). The same fully convolutional network runs at
two scales: on the whole image downscaled 4x to find the needle, and on full-resolution crops
around it for the mask the pose is measured from (the wire is only ~4 px wide at 1280x960).

torch is imported lazily by callers that need it (``console`` commands); importing this
module imports torch, so ``core.needle`` takes a segmenter object rather than this module.
"""

from __future__ import annotations

import copy
import io
import pickle
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from numpy.typing import NDArray
from torch import nn

# Where `stitch train needle-unet` writes by default; read it with
# ``console.weights.read_shipped_unet()`` (a package resource), never from here.
WEIGHTS_PATH = Path(__file__).resolve().parent / "weights" / "needle_unet.pt"
NEEDLE, THREAD, GRIPPER = 0, 1, 2  # output channels
# RGB normalisation (grey levels of the simulator's phantom and metal), fixed at training.
_MEAN = torch.tensor([140.0, 90.0, 90.0]).view(1, 3, 1, 1)
_STD = torch.tensor([50.0, 40.0, 40.0]).view(1, 3, 1, 1)


def _block(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, padding=1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
        nn.Conv2d(c_out, c_out, 3, padding=1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class UNet(nn.Module):
    """Encoder-decoder with skip connections; ``levels`` poolings of 2x, ``base`` channels.

    Input (B, 3, H, W) float RGB 0-255 with H, W multiples of 2**levels; output (B, 3, H, W)
    logits (needle, thread, gripper).
    """

    def __init__(self, base: int = 8, levels: int = 3, out_channels: int = 3) -> None:
        super().__init__()
        self.levels = levels
        chans = [base * 2**i for i in range(levels + 1)]
        self.down = nn.ModuleList([_block(3, chans[0])])
        self.down.extend(_block(chans[i], chans[i + 1]) for i in range(levels))
        self.up = nn.ModuleList(
            nn.ConvTranspose2d(chans[i + 1], chans[i], 2, stride=2) for i in reversed(range(levels))
        )
        self.dec = nn.ModuleList(_block(2 * chans[i], chans[i]) for i in reversed(range(levels)))
        self.head = nn.Conv2d(chans[0], out_channels, 1)
        self.pool = nn.MaxPool2d(2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = (x - _MEAN.to(x.device)) / _STD.to(x.device)
        skips = []
        for i, block in enumerate(self.down):
            x = block(x if i == 0 else self.pool(x))
            skips.append(x)
        x = skips.pop()
        for up, dec in zip(self.up, self.dec):
            x = dec(torch.cat([up(x), skips.pop()], dim=1))
        return self.head(x)


@dataclass(frozen=True)
class Masks:
    """Per-pixel probabilities (H, W) float32 in [0, 1]: needle, thread and gripper."""

    needle: NDArray[np.float32]
    thread: NDArray[np.float32]
    gripper: NDArray[np.float32]


def _fused(model: UNet) -> UNet:
    """An inference copy with each BatchNorm folded into its convolution (same outputs)."""
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    m = copy.deepcopy(model).eval()
    for block in list(m.down) + list(m.dec):
        for i in (0, 3):
            block[i] = fuse_conv_bn_eval(block[i], block[i + 1])
            block[i + 1] = nn.Identity()
    return m


def _frozen(model: UNet, multiple: int) -> torch.jit.ScriptModule:
    """``model`` traced and frozen (weights as constants): the same outputs for any input
    size (the network has no size-dependent branches), ~15 % less CPU per crop than eager
    (no module dispatch; measured on the bench's needle crops). Thread-safe to call."""
    example = torch.zeros(1, 3, multiple, multiple).contiguous(memory_format=torch.channels_last)
    with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings():
        # torch 2.13 (pinned) marks tracing deprecated in favour of torch.compile, which
        # needs a C++ toolchain at run time; tracing is still supported there
        warnings.filterwarnings("ignore", category=DeprecationWarning, module=r"torch\.jit")
        # (no trace check: it traces a second time, ~2 s per load here, and the frozen model is
        # checked against the eager one in tests/test_unet.py)
        return torch.jit.freeze(torch.jit.trace(model, example, check_trace=False))


class UNetSegmenter:
    """Runs a trained :class:`UNet` on uint8 RGB images of any size (padded internally)."""

    def __init__(self, model: UNet) -> None:
        self._multiple = 2**model.levels
        # channels-last convolutions run ~25 % faster on the CPU (measured at 320x240)
        self.model = _frozen(_fused(model).to(memory_format=torch.channels_last), self._multiple)

    @property
    def multiple(self) -> int:
        """Inputs are padded to a multiple of this many pixels (2 ** levels)."""
        return self._multiple

    @property
    def reach_px(self) -> int:
        """How far from an output pixel the input still changes it, rounded up to
        :attr:`multiple`: the 3x3 convolutions reach 2 px per level on the way down (and at
        the bottom), 2 on the way up, each in its level's pixels; pooling and up-sampling stay
        within cells of :attr:`multiple` pixels. Row bands cut at multiples of it and
        overlapping by this much give the whole image's outputs, to float rounding (checked
        in the tests)."""
        levels = self._multiple.bit_length() - 1
        convs = 2 * (2 ** (levels + 1) - 1) + 2 * (2**levels - 1)
        return -(-convs // self._multiple) * self._multiple

    @classmethod
    def from_state(cls, state: dict) -> "UNetSegmenter":
        """A segmenter from a checkpoint dict ``{"config": {...}, "state_dict": ...}``."""
        model = UNet(**state["config"])
        model.load_state_dict(state["state_dict"])
        return cls(model)

    def __call__(self, image: NDArray[np.uint8]) -> Masks:
        """(H, W, 3) uint8 RGB -> needle, thread and gripper probabilities."""
        img = np.asarray(image)
        if img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"segmenter expects an (H, W, 3) RGB image, got {img.shape}")
        h, w = img.shape[:2]
        m = self._multiple
        ph, pw = (-h) % m, (-w) % m
        x = torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None].float()
        if ph or pw:
            x = nn.functional.pad(x, (0, pw, 0, ph), mode="replicate")
        with torch.inference_mode():
            out = self.model(x.contiguous(memory_format=torch.channels_last))
            p = torch.sigmoid(out)[0, :, :h, :w].contiguous().numpy()
        return Masks(p[NEEDLE], p[THREAD], p[GRIPPER])


def load_unet(data: bytes) -> UNetSegmenter:
    """A segmenter from the bytes of a weights file written by ``torch.save(checkpoint(...))``.

    The bytes come from ``console.weights.read_shipped_unet()`` or a file the user names;
    checked as :func:`load_unet_model` does."""
    return UNetSegmenter(load_unet_model(data)[0])


def load_unet_model(data: bytes) -> tuple[UNet, dict]:
    """The (trainable, unfused) network in a weights file's bytes, and its metadata.

    Only tensors and plain data are unpickled (``weights_only=True``): a weights file the
    user names cannot run code. A damaged or foreign file raises ValueError, one line.
    """
    try:
        state = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several kinds for a damaged or foreign file
        if isinstance(exc, pickle.UnpicklingError):
            why = "damaged, or holds more than tensors and plain data"
        else:
            first = next((ln.strip() for ln in str(exc).splitlines() if ln.strip()), "")
            why = f"{type(exc).__name__}: {first[:120]}" if first else type(exc).__name__
        raise ValueError(f"not a needle U-Net weights file ({why})") from None
    if not isinstance(state, dict) or not {"config", "state_dict"} <= state.keys():
        raise ValueError("not a needle U-Net weights file (no config and state_dict)")
    try:
        model = UNet(**state["config"])
        model.load_state_dict(state["state_dict"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        first = next((ln.strip() for ln in str(exc).splitlines() if ln.strip()), "")
        raise ValueError(f"damaged needle U-Net weights file ({type(exc).__name__}: "
                         f"{first[:120]})") from None
    return model, dict(state.get("meta", {}))


def checkpoint(model: UNet, **meta: object) -> dict:
    """The dict saved as the weights file: model config, state dict and training metadata."""
    cfg = {"base": model.down[0][0].out_channels, "levels": model.levels,
           "out_channels": model.head.out_channels}
    return {"config": cfg, "state_dict": model.state_dict(), "meta": dict(meta)}


def _soft_dice(p: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    return 1.0 - (2.0 * (p * t).sum() + 1.0) / (p.sum() + t.sum() + 1.0)


def segmentation_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """BCE on every channel plus soft Dice per channel (the needle and thread are thin and
    rare: with BCE alone their channels settle on "never")."""
    t = target.float()
    bce = nn.functional.binary_cross_entropy_with_logits(
        logits, t, pos_weight=torch.tensor([4.0, 4.0, 1.0]).view(1, 3, 1, 1)
    )
    p = torch.sigmoid(logits)
    dice = (_soft_dice(p[:, NEEDLE], t[:, NEEDLE]) + 0.5 * _soft_dice(p[:, THREAD], t[:, THREAD])
            + 0.5 * _soft_dice(p[:, GRIPPER], t[:, GRIPPER]))
    return bce + dice


def _augment(x: torch.Tensor, y: torch.Tensor, g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Flips and a per-image gain (0.6-1.4) and offset: the needle is the same mirrored,
    dimmer or brighter, also beyond the light levels rendered for training."""
    if torch.rand(1, generator=g).item() < 0.5:
        x, y = x.flip(-1), y.flip(-1)
    if torch.rand(1, generator=g).item() < 0.5:
        x, y = x.flip(-2), y.flip(-2)
    b = x.shape[0]
    gain = 0.6 + 0.8 * torch.rand(b, 1, 1, 1, generator=g)  # wider than the rendered light
    offset = 20.0 * (torch.rand(b, 1, 1, 1, generator=g) - 0.5)
    return (x * gain + offset).clamp(0, 255), y


def train_unet(
    model: UNet,
    sets: list,
    steps: int,
    batch: int,
    seed: int,
    lr: float = 3e-3,
    crop_px: int = 128,
    progress=None,
) -> list[float]:
    """Adam on batches drawn in turn from each set (``SegmentationSet``s: fine, coarse).

    Each batch is cut to a random ``crop_px`` square (the network is fully convolutional;
    small crops make a step cheap on a CPU). Deterministic for a seed on one machine;
    returns the loss per step; ``progress(loss)`` after each step.
    """
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=max(steps, 1))
    model.train()
    losses = []
    for step in range(steps):
        s = sets[step % len(sets)]
        idx = torch.randint(0, len(s), (batch,), generator=g).numpy()
        h, w = s.images.shape[1:3]
        v0 = int(torch.randint(0, max(h - crop_px, 0) + 1, (1,), generator=g))
        u0 = int(torch.randint(0, max(w - crop_px, 0) + 1, (1,), generator=g))
        win = (slice(v0, v0 + crop_px), slice(u0, u0 + crop_px))
        x = torch.from_numpy(s.images[idx][:, win[0], win[1]]).permute(0, 3, 1, 2).float()
        y = torch.from_numpy(np.ascontiguousarray(s.targets[idx][:, :, win[0], win[1]]))
        x, y = _augment(x, y, g)
        loss = segmentation_loss(model(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if progress is not None:
            progress(losses[-1])
    model.eval()
    return losses


def mask_iou(segmenter: UNetSegmenter, s, channel: int = NEEDLE, threshold: float = 0.5) -> float:
    """Intersection over union of thresholded predictions and targets, pooled over a set."""
    inter = union = 0
    for img, tgt in zip(s.images, s.targets):
        m = segmenter(img)
        pred = (m.needle, m.thread, m.gripper)[channel] >= threshold
        t = tgt[channel].astype(bool)
        inter += int(np.count_nonzero(pred & t))
        union += int(np.count_nonzero(pred | t))
    return inter / union if union else 1.0
