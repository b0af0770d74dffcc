"""The data order and augmentation: `EpochSampler` + `SeededItems` make both a pure function of (seed,
epoch, position), so a resumed run sees exactly the batches a straight run would.

Augmentation: only photometric colour jitter is offered (openpi's brightness/contrast/saturation). It moves
no pixel, so the cached token grid stays aligned with the image; geometric augmentation (openpi's crop and
rotation) would need the same warp of the targets and is deliberately not offered, as Spatial Forcing's pi0
port also disables it while aligning.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterator

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler


class EpochSampler(Sampler[int]):
    """A shuffled pass over `n` items per epoch, the order a pure function of (seed, epoch); rank r of w
    takes every w-th item; `start` skips that many of this rank's items (resume mid-epoch). Yields
    `epoch * n + i`, so `SeededItems` can seed per-sample randomness by epoch and item."""

    def __init__(self, n: int, seed: int, rank: int = 0, world: int = 1):
        self.n, self.seed, self.rank, self.world = n, seed, rank, world
        self.epoch, self.start = 0, 0

    def set_position(self, epoch: int, start: int) -> None:
        self.epoch, self.start = epoch, start

    def order(self, epoch: int) -> np.ndarray:
        perm = np.random.default_rng([self.seed, epoch]).permutation(self.n)
        return perm[self.rank :: self.world]

    def __iter__(self) -> Iterator[int]:
        for i in self.order(self.epoch)[self.start :]:
            yield self.epoch * self.n + int(i)

    def __len__(self) -> int:
        return len(self.order(self.epoch)) - self.start


class SeededItems(Dataset):
    """Wraps a dataset so item `epoch * n + i` is sample i with torch's RNG seeded from (seed, epoch, i)
    while it is read: augmentation is reproducible wherever and whenever the sample is loaded."""

    def __init__(self, dataset, seed: int):
        self.dataset, self.seed, self.n = dataset, seed, len(dataset)

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, key: int) -> dict:
        epoch, i = divmod(int(key), self.n)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(zlib.crc32(f"{self.seed}/{epoch}/{i}".encode()))
            return self.dataset[i]


def color_jitter():
    """openpi's photometric augmentation (brightness 0.3, contrast 0.4, saturation 0.5), via lerobot."""
    from lerobot.transforms.transforms import ImageTransformConfig, ImageTransforms, ImageTransformsConfig

    tfs = {
        "brightness": ImageTransformConfig(type="ColorJitter", kwargs={"brightness": (0.7, 1.3)}),
        "contrast": ImageTransformConfig(type="ColorJitter", kwargs={"contrast": (0.6, 1.4)}),
        "saturation": ImageTransformConfig(type="ColorJitter", kwargs={"saturation": (0.5, 1.5)}),
    }
    return ImageTransforms(ImageTransformsConfig(enable=True, max_num_transforms=3, tfs=tfs))
