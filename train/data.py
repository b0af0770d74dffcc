"""The training data: a LeRobot v3 dataset joined with a feature store's cached targets by global `index`.

* `open_store` / `open_dataset_meta` open the two halves; the dataset is the store's `source.dataset_root`
  (relative to the store for a converted source, e.g. 'dataset').
* `check_store` compares the manifest with the policy config and the dataset before step 1 (format version,
  cameras and their order, student grid, teacher dimension, fps, frame counts) and names every difference.
* `TargetJoin` is the DataLoader's collate: it batches the dataset samples and adds the targets of the batch
  in one store lookup, in the worker, as `observation.align.mask` (`B V L` bool) and `observation.align.tokens`
  (`K D_T`). Frames the store has no row for get an empty mask (they train the action loss only).
* `EpochSampler` + `SeededItems` make the data order and any augmentation a pure function of (seed, epoch,
  position), so a resumed run sees exactly the batches a straight run would.

Augmentation: only photometric colour jitter is offered (openpi's brightness/contrast/saturation). It moves
no pixel, so the cached token grid stays aligned with the image; geometric augmentation (openpi's crop and
rotation) would need the same warp of the targets and is deliberately not offered, as Spatial Forcing's pi0
port also disables it while aligning.
"""

from __future__ import annotations

import zlib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from sam3d.errors import UserError
from sam3d.schemas.manifest import Manifest
from sam3d.schemas.store import StoreError, StoreReader
from sam3d.schemas.version import IncompatibleStoreError
from sam3d.train.policy.configuration_pi0_align import PI0AlignConfig
from sam3d.train.policy.modeling_pi0_align import ALIGN_MASK, ALIGN_TOKENS

SIGLIP_PATCH = 14


class StoreMismatchError(UserError, ValueError):
    """The store does not fit the policy or the dataset; the message names each difference."""


def open_store(cache: str | Path) -> StoreReader:
    root = Path(cache)
    if not root.is_dir():
        raise StoreMismatchError(f"{root}: no such feature store (a folder written by `sam3d annotate`)")
    try:
        return StoreReader(root)
    except IncompatibleStoreError as e:
        raise StoreMismatchError(f"{root}: format version: {e}") from e
    except (StoreError, ValueError) as e:
        raise StoreMismatchError(f"{root}: {e}") from e


def dataset_root(store_root: str | Path, manifest: Manifest) -> Path:
    """Where the store's LeRobot dataset lives: `source.dataset_root`, relative to the store if not absolute."""
    root = Path(manifest.source.dataset_root)
    return root if root.is_absolute() else Path(store_root) / root


def open_dataset_meta(store: StoreReader):
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    root = dataset_root(store.root, store.manifest)
    if not (root / "meta" / "info.json").is_file():
        raise StoreMismatchError(
            f"{store.root}: the store's dataset {root} (manifest source.dataset_root) is not a LeRobot v3 dataset"
        )
    return LeRobotDatasetMetadata(store.manifest.source.repo_id or "local/dataset", root=root)


def policy_cameras(manifest: Manifest, ds_meta) -> list[str]:
    """A fresh policy's camera order: the store's cameras in its (student) order, then any other dataset
    camera (fed to pi0, with no targets)."""
    rest = [k for k in ds_meta.camera_keys if k not in manifest.cameras]
    return list(manifest.cameras) + rest


def store_differences(
    manifest: Manifest, config: PI0AlignConfig, ds_meta, store: StoreReader | None = None
) -> list[str]:
    """Every way the store disagrees with the policy config or the dataset, as readable lines."""
    diffs = []
    grid = manifest.student_grid
    res = config.image_resolution
    if (grid.input_size, grid.input_size) != tuple(res):
        diffs.append(
            f"student grid: store input size {grid.input_size} px, policy image_resolution {tuple(res)}"
        )
    if grid.patch_size != SIGLIP_PATCH:
        diffs.append(f"student grid: store patch {grid.patch_size}, pi0's SigLIP patch {SIGLIP_PATCH}")
    if grid.tokens_per_camera != config.tokens_per_camera:
        diffs.append(
            f"student grid: store {grid.grid_h}x{grid.grid_w} tokens per camera, policy "
            f"{config.tokens_per_camera}"
        )
    if grid.resize != "resize_with_pad":
        diffs.append(f"student grid: store resize {grid.resize!r}, pi0 uses 'resize_with_pad'")
    if manifest.teacher.dim != config.teacher_dim:
        diffs.append(
            f"teacher dimension: store D_T {manifest.teacher.dim} ({manifest.teacher.name}), policy "
            f"projector outputs {config.teacher_dim}"
        )
    if list(manifest.cameras) != config.aligned_cameras:
        diffs.append(f"cameras: store {list(manifest.cameras)}, policy aligns {config.aligned_cameras}")
    order = [c for c in config.camera_keys if c in manifest.cameras]
    if set(order) != set(manifest.cameras):
        missing = [c for c in manifest.cameras if c not in config.camera_keys]
        diffs.append(f"cameras: store cameras {missing} are not policy inputs {config.camera_keys}")
    elif order != list(manifest.cameras):
        diffs.append(f"cameras: store order {list(manifest.cameras)}, policy order {order}")
    absent = [c for c in manifest.cameras if c not in ds_meta.camera_keys]
    if absent:
        diffs.append(
            f"cameras: store cameras {absent} are not in the dataset (its cameras: {ds_meta.camera_keys})"
        )
    if abs(manifest.fps - ds_meta.fps) > 1e-6:
        diffs.append(f"fps: store {manifest.fps}, dataset {ds_meta.fps}")
    if store is not None and len(store.indices):
        if store.indices[-1] >= ds_meta.total_frames:
            diffs.append(
                f"frames: store has global index {int(store.indices[-1])}, dataset only "
                f"{ds_meta.total_frames} frames (a store of another dataset?)"
            )
        lengths = dict(zip(ds_meta.episodes["episode_index"], ds_meta.episodes["length"], strict=True))
        bad = [e for e, entry in store.done.items() if lengths.get(e) != entry.frames]
        if bad:
            e = bad[0]
            diffs.append(
                f"frames: episode {e} has {store.done[e].frames} frames in the store, "
                f"{lengths.get(e, 'none')} in the dataset"
            )
    return diffs


def check_store(
    manifest: Manifest, config: PI0AlignConfig, ds_meta, store: StoreReader | None = None
) -> None:
    diffs = store_differences(manifest, config, ds_meta, store)
    if diffs:
        where = f"{store.root}: " if store is not None else ""
        raise StoreMismatchError(
            where + "the store does not match the policy/dataset:\n  - " + "\n  - ".join(diffs)
        )


class TargetJoin:
    """DataLoader collate: lerobot's batching, plus the batch's cached targets looked up by global `index`."""

    def __init__(self, store: StoreReader | None, language_columns: bool = False):
        self.store = store
        self.language_columns = language_columns

    def __call__(self, samples: list[dict]) -> dict:
        if self.language_columns:
            from lerobot.utils.collate import lerobot_collate_fn

            batch = lerobot_collate_fn(samples)
        else:
            batch = torch.utils.data.default_collate(samples)
        if self.store is not None:
            mask, tokens = self.targets(batch["index"].numpy())
            batch[ALIGN_MASK] = torch.from_numpy(mask)
            batch[ALIGN_TOKENS] = torch.from_numpy(tokens)
        return batch

    def targets(self, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """-> (mask `B V L` bool, tokens `K D_T` float32); frames without a store row get an empty mask."""
        store = self.store
        have = np.isin(index, store.indices)
        if have.all():
            return store.lookup(index)
        mask = np.zeros((len(index), len(store.cameras), store.n_tokens), bool)
        tokens = np.zeros((0, store.dim), np.float32)
        if have.any():
            mask[have], tokens = store.lookup(index[have])
        return mask, tokens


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
