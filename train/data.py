"""The training data: a LeRobot v3 dataset joined with a feature store's cached targets by global `index`.

* `open_store` / `open_dataset_meta` open the two halves; the dataset is the store's `source.dataset_root`
  (relative to the store for a converted source, e.g. 'dataset').
* `verified_store` checks the store against its journal before step 1 (`sam3d verify`'s checks: every file
  present, sizes and headers readable and, with verify "full", every file's sha256; "quick" skips the
  hashing): a corrupt store is refused naming the file and `sam3d verify`. `training_episodes` refuses an
  incomplete one naming the dataset episodes without targets, or (allow_incomplete) keeps the finished ones.
* `check_store` compares the manifest with the policy config and the dataset before step 1 (format version,
  cameras and their order, student grid, teacher dimension, fps, frame counts) and names every difference.
  `prepare_store` is all of it in one call, for `lerobot-train`'s path (the policy runs it when built).
* `CheckedStoreReader` reads the token packs with plain reads (a pack cut short under a memory map would
  kill the process with SIGBUS) and checks before each read that the pack is still the file verified before
  step 1 (inode, size, mtime): a pack changed mid-run stops training with `PackReadError` naming it.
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

import json
import os
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from sam3d.errors import UserError
from sam3d.schemas import codec, layout
from sam3d.schemas.manifest import Manifest
from sam3d.schemas.store import StoreError, StoreReader, done_episodes, read_journal, read_manifest
from sam3d.schemas.version import IncompatibleStoreError
from sam3d.train.policy.configuration_pi0_align import PI0AlignConfig
from sam3d.train.policy.modeling_pi0_align import ALIGN_MASK, ALIGN_TOKENS

SIGLIP_PATCH = 14


class StoreMismatchError(UserError, ValueError):
    """The store does not fit the policy or the dataset; the message names each difference."""


class StoreCorruptError(UserError, ValueError):
    """The store fails `sam3d verify`'s checks (a file missing, cut or changed); the message names the file."""


class StoreIncompleteError(UserError, ValueError):
    """Dataset episodes have no targets in the store yet; the message names them."""


class PackReadError(UserError, ValueError):
    """A token pack could not be read mid-run, or changed since it was verified; the message names it."""


VERIFY_MODES = ("full", "quick")


def open_store(cache: str | Path, reader: type[StoreReader] = StoreReader) -> StoreReader:
    root = Path(cache)
    read_store_manifest(root)
    try:
        return reader(root)
    except (StoreError, ValueError, OSError) as e:
        raise StoreMismatchError(f"{root}: {e}") from e


def read_store_manifest(root: Path) -> Manifest:
    """The manifest, or a clear refusal: no store there, or a format version this code does not read."""
    if not root.is_dir():
        raise StoreMismatchError(f"{root}: no such feature store (a folder written by `sam3d annotate`)")
    try:
        return read_manifest(root)
    except IncompatibleStoreError as e:
        raise StoreMismatchError(f"{root}: format version: {e}") from e
    except (StoreError, ValueError) as e:
        raise StoreMismatchError(f"{root}: {e}") from e


@dataclass(frozen=True)
class Verified:
    """What the pre-step-1 verification did: its mode, the bytes hashed and how long it took."""

    mode: str
    episodes: int
    bytes_hashed: int
    seconds: float

    @property
    def gb_per_s(self) -> float:
        return self.bytes_hashed / 1e9 / self.seconds if self.seconds > 0 else 0.0

    def to_dict(self) -> dict:
        return {
            "mode": self.mode,
            "episodes": self.episodes,
            "bytes_hashed": self.bytes_hashed,
            "seconds": round(self.seconds, 3),
        }


def verify_for_training(root: str | Path, mode: str = "full", progress: bool = True) -> Verified:
    """`sam3d verify`'s checks of every finished episode (mode "quick": no sha256), with a progress bar;
    a corrupt store raises `StoreCorruptError` naming the first bad file. Incompleteness is left to
    `training_episodes`, which knows the dataset."""
    from sam3d.schemas.verify import verify_store

    if mode not in VERIFY_MODES:
        raise ValueError(f"verify must be one of {', '.join(VERIFY_MODES)}, got {mode!r}")
    root = Path(root)
    from tqdm import tqdm

    bar = tqdm(desc=f"verify store ({mode})", unit="episode", disable=not progress, leave=False)

    def advance(n: int, total: int) -> None:
        bar.total = total
        bar.update(n - bar.n)

    t0 = time.perf_counter()
    try:
        report = verify_store(root, checksums=mode == "full", progress=advance)
    finally:
        bar.close()
    seconds = time.perf_counter() - t0
    corrupt = [p for p in report.problems if p.corrupt]
    if corrupt:
        first = corrupt[0]
        more = f" (and {len(corrupt) - 1} more problem(s))" if len(corrupt) > 1 else ""
        raise StoreCorruptError(
            f"{first.path}: {first.message}{more}; the store is corrupt and will not be trained on: "
            f"`sam3d verify {root}` lists every problem"
        )
    return Verified(mode, report.episodes_done, report.bytes_hashed, seconds)


def training_episodes(
    root: str | Path, ds_meta, allow_incomplete: bool = False, hint: str = "--allow-incomplete"
) -> tuple[list[int], list[int]]:
    """-> (dataset episodes the store has finished: the ones to train on, the others). Episodes without
    targets are refused (`StoreIncompleteError`, naming them) unless `allow_incomplete`; then they are left
    out of sampling, never trained without targets. Read from the journal: no hashing."""
    root = Path(root)
    done = set(done_episodes(read_journal(root)[0]))
    episodes = [int(e) for e in ds_meta.episodes["episode_index"]]
    missing = [e for e in episodes if e not in done]
    finished = [e for e in episodes if e in done]
    if missing and (not allow_incomplete or not finished):
        head = ", ".join(map(str, missing[:20])) + (" ..." if len(missing) > 20 else "")
        how = (
            "finish the annotation (rerun `sam3d annotate` with the same --out to resume)"
            + (f", or pass {hint} to train on the {len(finished)} finished episode(s) only" if hint else "")
            if finished
            else "annotate at least one episode first"
        )
        raise StoreIncompleteError(
            f"{root}: the store is incomplete: {len(missing)} of the dataset's {len(episodes)} episodes "
            f"have no targets (episodes {head}); {how}"
        )
    return finished, missing


def prepare_store(
    root: str | Path, config: PI0AlignConfig, ds_meta, verify: str = "full", progress: bool = True
) -> CheckedStoreReader:
    """Every pre-step-1 check of `lerobot-train`'s path, cheapest first: manifest against the policy and the
    dataset, completeness, verification against the journal, frame counts; -> the reader to train from."""
    root = Path(root)
    manifest = read_store_manifest(root)
    check_store(manifest, config, ds_meta)
    training_episodes(root, ds_meta, allow_incomplete=False, hint="")
    verify_for_training(root, verify, progress)
    store = open_checked_store(root)
    check_store(manifest, config, ds_meta, store)
    return store


def dataset_root(store_root: str | Path, manifest: Manifest) -> Path:
    """Where the store's LeRobot dataset lives: `source.dataset_root`, relative to the store if not absolute."""
    root = Path(manifest.source.dataset_root)
    return root if root.is_absolute() else Path(store_root) / root


def open_dataset_meta(store: StoreReader):
    return dataset_meta_of(store.root, store.manifest)


def dataset_meta_of(store_root: str | Path, manifest: Manifest):
    """The metadata of the store's LeRobot dataset (`source.dataset_root`), or a clear refusal."""
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    root = dataset_root(store_root, manifest)
    if not (root / "meta" / "info.json").is_file():
        raise StoreMismatchError(
            f"{store_root}: the store's dataset {root} (manifest source.dataset_root) is not a LeRobot v3 dataset"
        )
    return LeRobotDatasetMetadata(manifest.source.repo_id or "local/dataset", root=root)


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


def open_checked_store(root: str | Path) -> CheckedStoreReader:
    return open_store(root, reader=CheckedStoreReader)


def _identity(path: Path) -> tuple[int, int, int]:
    st = os.stat(path)
    return st.st_ino, st.st_size, st.st_mtime_ns


_NP_DTYPES = {"F16": np.float16, "F32": np.float32, "I8": np.int8}


class CheckedStoreReader(StoreReader):
    """A `StoreReader` whose token reads never use a memory map and never read a pack that changed since it
    was opened (`PackReadError` names it). Opened right after verification, so 'opened' is 'verified'."""

    def __init__(self, root: str | Path):
        super().__init__(root)
        self._identity = {e: _identity(self._pack_path(e)) for e in sorted(self.done)}
        self._layout: dict[int, dict] = {}  # episode -> safetensors header (parsed once per process)
        self._fds: dict[int, int] = {}
        self._checked: set[int] = set()

    def __getstate__(self):
        state = super().__getstate__()
        state["_fds"] = {}  # file descriptors are per process
        return state

    def _pack_path(self, episode: int) -> Path:
        return self.root / layout.episode_path("tokens", episode)

    def _fail(self, episode: int, why: str) -> PackReadError:
        return PackReadError(
            f"{self._pack_path(episode)}: the token pack of episode {episode} cannot be read ({why}); it is "
            f"no longer the file verified before step 1. Training stopped; the last checkpoint is intact. "
            f"Check the store with `sam3d verify {self.root}`, repair it, then continue with --resume"
        )

    def _tensor(self, episode: int, name: str, offset: int, count: int) -> np.ndarray:
        path = self._pack_path(episode)
        try:
            if episode not in self._checked:  # once per pack and lookup: a stat is most of a small read
                if _identity(path) != self._identity[episode]:
                    raise self._fail(episode, "changed on disk since training started")
                self._checked.add(episode)
            fd = self._fds.get(episode)
            if fd is None:
                fd = self._fds[episode] = os.open(path, os.O_RDONLY)
                (n,) = np.frombuffer(os.pread(fd, 8, 0), "<u8")
                self._layout[episode] = json.loads(os.pread(fd, int(n), 8)) | {"_base": 8 + int(n)}
            head = self._layout[episode]
            info = head[name]
            dtype = np.dtype(_NP_DTYPES[info["dtype"]])
            row = int(np.prod(info["shape"][1:], dtype=np.int64)) * dtype.itemsize
            start = head["_base"] + info["data_offsets"][0] + offset * row
            want = count * row
            data = os.pread(fd, want, start)
        except PackReadError:
            raise
        except (OSError, ValueError, KeyError) as e:
            raise self._fail(episode, f"{type(e).__name__}: {e}") from e
        if len(data) != want:
            raise self._fail(episode, f"{len(data)} of {want} bytes at offset {start}: the file was cut")
        return np.frombuffer(data, dtype).reshape(count, *info["shape"][1:])

    def lookup(self, indices) -> tuple[np.ndarray, np.ndarray]:
        self._checked: set[int] = set()
        return super().lookup(indices)

    def _read(self, episode: int, offset: int, count: int) -> np.ndarray:
        tok = self._tensor(episode, "tokens", offset, count)
        if self.manifest.token_pack.dtype == "int8":
            return codec.dequantize_int8(tok, self._tensor(episode, "scales", offset, count))
        return tok.astype(np.float32)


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
