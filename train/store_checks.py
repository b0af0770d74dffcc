"""The store checked before step 1: complete, intact and fitting the policy and the dataset, or refused
with a message naming what is wrong; then opened for training.

* `open_store` / `open_dataset_meta` open the two halves; the dataset is the store's `source.dataset_root`
  (relative to the store for a converted source, e.g. 'dataset').
* `verify_for_training` checks the store against its journal before step 1 (`sam3d verify`'s checks: every
  file present, sizes and headers readable and, with verify "full", every file's sha256; "quick" skips the
  hashing): a corrupt store is refused naming the file and `sam3d verify`. `training_episodes` refuses an
  incomplete one naming the dataset episodes without targets, or (allow_incomplete) keeps the finished ones.
* `check_store` compares the manifest with the policy config and the dataset before step 1 (format version,
  cameras and their order, student grid, teacher dimension, fps, frame counts) and names every difference.
  `prepare_store` is all of it in one call, for `lerobot-train`'s path (the policy runs it when built).
* `open_checked_store` opens the verified store with `join.CheckedStoreReader`, the reader training reads from.
"""

from __future__ import annotations

import time
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path

from sam3d import console
from sam3d.errors import UserError
from sam3d.schemas.manifest import Manifest
from sam3d.schemas.store import (
    StoreError,
    StoreReader,
    done_episodes,
    read_journal,
    read_manifest,
    rejected_episodes,
)
from sam3d.schemas.version import IncompatibleStoreError
from sam3d.train.join import CheckedStoreReader
from sam3d.train.keys import key_map
from sam3d.train.policy.configuration_pi0_align import PI0AlignConfig

SIGLIP_PATCH = 14


class StoreMismatchError(UserError, ValueError):
    """The store does not fit the policy or the dataset; the message names each difference."""


class StoreCorruptError(UserError, ValueError):
    """The store fails `sam3d verify`'s checks (a file missing, cut or changed); the message names the file."""


class StoreIncompleteError(UserError, ValueError):
    """Dataset episodes have no targets in the store yet; the message names them."""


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

    def summary(self) -> str:
        """E.g. `full verification of 4 episode(s) passed (0.004 GB hashed at 0.08 GB/s)`."""
        hashed = (
            f" ({self.bytes_hashed / 1e9:.3f} GB hashed at {self.gb_per_s:.2f} GB/s)"
            if self.bytes_hashed
            else ""
        )
        return f"{self.mode} verification of {self.episodes} episode(s) passed{hashed}"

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
    # A transient bar on a terminal (the line after it says what was verified); `progress=False` (the
    # processes that do not report) shows none.
    name = f"verify store ({mode})"
    bar_cm = (
        console.progress(name, unit="episode", transient=True)
        if progress
        else nullcontext(console.Bar(name, None, "episode"))
    )
    t0 = time.perf_counter()
    with bar_cm as bar:
        report = verify_store(
            root, checksums=mode == "full", progress=lambda n, total: bar.update(completed=n, total=total)
        )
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
    out of sampling, never trained without targets. Episodes the journal marks rejected (an edits file's,
    applied by `sam3d annotate --edits`) are in neither list: never trained on. Read from the journal: no
    hashing. Episodes the manifest records as absent from a partial local copy are in neither list."""
    root = Path(root)
    entries = read_journal(root)[0]
    done, rejected = set(done_episodes(entries)), set(rejected_episodes(entries))
    # Absent from the dataset's local copy when it was annotated (a partial download): not in the store
    # and not readable from the dataset, so neither trained on nor owed.
    absent = set(read_store_manifest(root).source.absent_episodes)
    episodes = [int(e) for e in ds_meta.episodes["episode_index"] if int(e) not in absent]
    missing = [e for e in episodes if e not in done]
    finished = [e for e in episodes if e in done and e not in rejected]
    if not finished and not missing:
        raise StoreIncompleteError(f"{root}: every finished episode is rejected (the edits file's marks)")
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
    """A fresh policy's camera order (dataset keys): every dataset camera in the dataset's order, the order
    lerobot's `make_policy` gives pi0's image inputs, when the store's cameras follow it (a store written
    by this version always does); else the store's cameras in its order, then the others (no targets)."""
    cams = list(ds_meta.camera_keys)
    if [c for c in cams if c in manifest.cameras] == list(manifest.cameras):
        return cams
    return list(manifest.cameras) + [k for k in cams if k not in manifest.cameras]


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
    keys = key_map(manifest, ds_meta.camera_keys)
    cams = [keys.get(c, c) for c in manifest.cameras]  # as the policy names them (train/keys.py)
    if cams != config.aligned_cameras:
        diffs.append(f"cameras: store {cams}, policy aligns {config.aligned_cameras}")
    order = [c for c in config.camera_keys if c in cams]
    if set(order) != set(cams):
        missing = [c for c in cams if c not in config.camera_keys]
        diffs.append(f"cameras: store cameras {missing} are not policy inputs {config.camera_keys}")
    elif order != cams:
        diffs.append(f"cameras: store order {cams}, policy order {order}")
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


def open_checked_store(root: str | Path) -> CheckedStoreReader:
    return open_store(root, reader=CheckedStoreReader)
