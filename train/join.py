"""The batch join: the DataLoader's collate adds each batch's cached targets, read from the token packs by
global `index`, to the dataset samples.

* `TargetJoin` is the collate: it batches the dataset samples and adds the targets of the batch in one store
  lookup, in the worker, as `observation.align.mask` (`B V L` bool) and `observation.align.tokens`
  (`K D_T`). Frames the store has no row for get an empty mask (they train the action loss only).
* `CheckedStoreReader` reads the token packs with plain reads (a pack cut short under a memory map would
  kill the process with SIGBUS) and checks before each read that the pack is still the file verified before
  step 1 (inode, size, mtime): a pack changed mid-run stops training with `PackReadError` naming it.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch

from sam3d.errors import UserError
from sam3d.schemas import codec, layout
from sam3d.schemas.store import StoreReader
from sam3d.train.policy.modeling_pi0_align import ALIGN_MASK, ALIGN_TOKENS


class PackReadError(UserError, ValueError):
    """A token pack could not be read mid-run, or changed since it was verified; the message names it."""


class TargetJoin:
    """DataLoader collate: lerobot's batching, plus the batch's cached targets looked up by global `index`."""

    def __init__(
        self, store: StoreReader | None, language_columns: bool = False, rename: dict[str, str] | None = None
    ):
        self.store = store
        self.language_columns = language_columns
        self.rename = rename or {}  # dataset key -> pi0's (train/keys.py)

    def __call__(self, samples: list[dict]) -> dict:
        if self.language_columns:
            from lerobot.utils.collate import lerobot_collate_fn

            batch = lerobot_collate_fn(samples)
        else:
            batch = torch.utils.data.default_collate(samples)
        if self.rename:
            batch = {self.rename.get(k, k): v for k, v in batch.items()}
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
