"""Named random streams: what the U-Net trains on, what we tune on, what the README reports.

A figure is only evidence on setups nobody tuned for. Every benchmark therefore draws from
one named stream and records it (and its seeds) in its JSON:

* ``train``: the U-Net's training data (``stitch train needle-unet``). Its seeds are the
  plain integers the shipped weights were made with (``default_rng(seed)``), so the shipped
  recipe still reproduces them.
* ``dev``: what a developer looks at while changing the code (benchmarks' default).
* ``report``: what the README quotes; never used while tuning.

Each stream owns the integers ``base .. base + SPAN - 1``: seed ``s`` of a stream is the
integer ``base + s``, used as the trial seed (``core.sim.trial.build_sim``) or as the entropy
of a generator. The three ranges do not overlap, so no scene, noise draw or trial of one
stream is one of another's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SPAN = 1_000_000_000


@dataclass(frozen=True)
class Stream:
    """One named stream of seeds (see the module docstring)."""

    name: str
    base: int
    doc: str

    def seed(self, s: int) -> int:
        """The global integer seed of this stream's seed ``s`` (0 <= s < SPAN)."""
        if not 0 <= s < SPAN:
            raise ValueError(f"seed {s} of stream {self.name!r} must be in [0, {SPAN})")
        return self.base + s

    def seeds(self, start: int, n: int) -> list[int]:
        return [self.seed(start + k) for k in range(n)]

    def rng(self, s: int) -> np.random.Generator:
        return np.random.default_rng(self.seed(s))


TRAINING = Stream("train", 0, "U-Net training data (the shipped weights' seeds)")
DEVELOPMENT = Stream("dev", 1 * SPAN, "tuning and development")
REPORTING = Stream("report", 2 * SPAN, "the README's figures; never used while tuning")
STREAMS: dict[str, Stream] = {s.name: s for s in (TRAINING, DEVELOPMENT, REPORTING)}


def stream(name: str) -> Stream:
    if name not in STREAMS:
        raise ValueError(f"unknown stream {name!r} (known: {', '.join(STREAMS)})")
    return STREAMS[name]
