"""Writing and reading a feature store (layout in `sam3d.schemas.layout`).

`StoreWriter` is what `annotate` writes through: every file goes to a temporary name in its own folder, is
fsynced and renamed into place, and an episode counts only once its `done` line (with each file's sha256)
is in the journal. A killed run leaves at most a `started` line and `.tmp` files, which a rerun redoes.

`StoreReader` is what `train` reads through: it loads the small per-row index of every finished episode
once, and opens the token packs lazily (memory-mapped by safetensors) in whichever process asks, so
DataLoader workers can fork.
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from safetensors import safe_open
from safetensors.numpy import save as safetensors_save

from sam3d.errors import UserError
from sam3d.schemas import codec, layout
from sam3d.schemas.fileio import atomic_write, sha256_bytes
from sam3d.schemas.manifest import Manifest
from sam3d.schemas.records import FRAME_ROWS_SCHEMA, EpisodeSubtasks, JournalEntry
from sam3d.schemas.version import check_compatible

PACK_METADATA_KEY = "sam3d"


class StoreError(UserError, ValueError):
    """A store or an episode written to it breaks the contract; the message names the file and episode."""


def read_manifest(root: str | Path) -> Manifest:
    path = Path(root) / layout.MANIFEST
    if not path.is_file():
        raise StoreError(f"{path}: no manifest; is {root} a feature store written by `sam3d annotate`?")
    raw = json.loads(path.read_text())
    check_compatible(str(raw.get("format_version", "?")))
    return Manifest.model_validate(raw)


def read_journal(root: str | Path) -> tuple[list[JournalEntry], bool]:
    """The journal's entries, and whether its last line was cut off (a run killed mid-append)."""
    path = Path(root) / layout.JOURNAL
    if not path.exists():
        return [], False
    text = path.read_text()
    lines = text.split("\n")
    truncated = bool(lines[-1])  # a complete journal ends with a newline
    entries = []
    for n, line in enumerate(lines[:-1], start=1):
        try:
            entries.append(JournalEntry.model_validate_json(line))
        except ValueError as e:
            raise StoreError(f"{path}:{n}: bad journal line: {e}") from e
    return entries, truncated


def pack_metadata(path: str | Path) -> dict[str, str]:
    """The metadata a token pack was written with (episode_index, dim, and int8_loss_error for int8)."""
    with safe_open(path, framework="numpy") as f:
        return json.loads((f.metadata() or {}).get(PACK_METADATA_KEY, "{}"))


def repair_journal(root: str | Path) -> bool:
    """Drop a journal's cut-off last line (a run killed mid-append), so the next line is not glued to it.
    Returns whether anything was dropped."""
    path = Path(root) / layout.JOURNAL
    if not path.exists():
        return False
    data = path.read_bytes()
    if not data or data.endswith(b"\n"):
        return False
    atomic_write(path, data[: data.rfind(b"\n") + 1])
    return True


def done_episodes(entries: Iterable[JournalEntry]) -> dict[int, JournalEntry]:
    return {e.episode_index: e for e in entries if e.event == "done"}


def rejected_episodes(entries: Iterable[JournalEntry]) -> list[int]:
    """Episodes the journal marks rejected (an edits file's `status = "rejected"`), sorted."""
    return sorted({e.episode_index for e in entries if e.event == "rejected"})


class StoreWriter:
    """Writes episodes into a store, atomically and journalled.

    `rows` are dicts with the `FRAME_ROWS_SCHEMA` fields except `token_offset` and `token_count`, one per
    (frame, camera) in frame order and, within a frame, the manifest's camera order. `row_tokens[i]` is
    the `k_i D_T` float array of row i's object tokens in raster order (k_i = popcount of its bitmap).
    """

    def __init__(self, root: str | Path, manifest: Manifest):
        self.root = Path(root)
        self.manifest = manifest
        repair_journal(self.root)
        self._done = set(done_episodes(read_journal(self.root)[0]))

    @classmethod
    def create(cls, root: str | Path, manifest: Manifest, *, resume: bool = True) -> StoreWriter:
        """Open a store for writing: a new one gets `manifest`; an existing one must have been made with the
        same settings (everything but `created`), else a rerun would mix incompatible targets."""
        root = Path(root)
        path = root / layout.MANIFEST
        if path.exists():
            old = read_manifest(root)
            if not resume:
                raise StoreError(f"{root} already holds a store; pass overwrite to replace it")
            diff = _manifest_diff(old, manifest)
            if diff:
                raise StoreError(
                    f"{path}: the existing store was made with other settings ({diff}); "
                    "use a new output folder or --overwrite"
                )
            manifest = old  # keep the original creation time: a resumed store is the same store
        else:
            atomic_write(path, manifest.to_json().encode())
        return cls(root, manifest)

    @property
    def done(self) -> set[int]:
        return set(self._done)

    def begin_episode(self, episode_index: int) -> None:
        self._append(JournalEntry(event="started", episode_index=episode_index))

    def write_episode(
        self,
        subtasks: EpisodeSubtasks,
        rows: Sequence[dict[str, Any]],
        row_tokens: Sequence[np.ndarray],
    ) -> JournalEntry:
        ep = subtasks.episode_index
        if ep not in self.manifest.episodes:
            raise StoreError(f"episode {ep} is not among the manifest's planned episodes")
        table, tokens = self._assemble(subtasks, rows, row_tokens)
        files = layout.episode_files(ep)
        metadata = {"episode_index": str(ep), "dim": str(self.manifest.teacher.dim)}
        if self.manifest.token_pack.dtype == "int8":
            # int8 is lossy: accepted only while the alignment loss it gives stays within
            # INT8_MAX_LOSS_ERROR of the exact targets' (checked on this episode's own tokens).
            err = codec.int8_loss_error(tokens)
            if err > codec.INT8_MAX_LOSS_ERROR:
                raise StoreError(
                    f"episode {ep}: int8 targets change the alignment loss by {err:.2e} (relative), more than "
                    f"the {codec.INT8_MAX_LOSS_ERROR:g} allowed; write this store as float16"
                )
            metadata["int8_loss_error"] = f"{err:.3e}"
        blobs = {
            files["subtasks"]: (subtasks.model_dump_json(indent=1) + "\n").encode(),
            files["frames"]: _parquet_bytes(table),
            # One metadata key holding sorted JSON: safetensors writes its metadata map in hash order, which
            # changes between processes, and a rerun must produce the same bytes.
            files["tokens"]: safetensors_save(
                codec.pack_tokens(tokens, self.manifest.token_pack.dtype),
                metadata={PACK_METADATA_KEY: json.dumps(metadata, sort_keys=True)},
            ),
        }
        for rel, data in blobs.items():
            atomic_write(self.root / rel, data)
        entry = JournalEntry(
            event="done",
            episode_index=ep,
            files={rel: sha256_bytes(b) for rel, b in blobs.items()},
            frames=subtasks.length,
            rows=table.num_rows,
            tokens=int(tokens.shape[0]),
        )
        self._append(entry)
        self._done.add(ep)
        return entry

    def _assemble(self, subtasks: EpisodeSubtasks, rows, row_tokens) -> tuple[pa.Table, np.ndarray]:
        ep, m = subtasks.episode_index, self.manifest
        cams, n_tok, dim = m.cameras, m.student_grid.tokens_per_camera, m.teacher.dim
        if len(rows) != len(row_tokens):
            raise StoreError(f"episode {ep}: {len(rows)} rows but {len(row_tokens)} token arrays")
        if len(rows) != subtasks.length * len(cams):
            raise StoreError(
                f"episode {ep}: {len(rows)} rows, expected {subtasks.length} frames x {len(cams)} cameras"
            )
        out, offset = [], 0
        for i, (row, tok) in enumerate(zip(rows, row_tokens, strict=True)):
            frame, cam = divmod(i, len(cams))
            where = f"episode {ep} frame {row.get('frame_index')} camera {row.get('camera')}"
            if row["episode_index"] != ep or row["frame_index"] != frame or row["camera"] != cams[cam]:
                raise StoreError(
                    f"{where}: rows must be in (frame, camera) order; expected frame {frame} {cams[cam]}"
                )
            count = codec.bitmap_popcount(row["token_mask"])
            if len(row["token_mask"]) != (n_tok + 7) // 8:
                raise StoreError(
                    f"{where}: token mask has {len(row['token_mask'])} bytes, grid needs {(n_tok + 7) // 8}"
                )
            if tok.shape != (count, dim):
                raise StoreError(
                    f"{where}: {tok.shape[0]}x{tok.shape[-1]} tokens for {count} object cells of width {dim}"
                )
            if not row["has_target"] and count:
                raise StoreError(f"{where}: no target but {count} object tokens")
            out.append(dict(row, token_offset=offset, token_count=count))
            offset += count
        tokens = np.concatenate(list(row_tokens), axis=0) if offset else np.zeros((0, dim), np.float32)
        return pa.Table.from_pylist(out, schema=FRAME_ROWS_SCHEMA), tokens

    def _append(self, entry: JournalEntry) -> None:
        # One write of one line, then fsync: a kill leaves either the whole line or a cut-off last line,
        # which readers ignore.
        line = (entry.model_dump_json() + "\n").encode()
        fd = os.open(self.root / layout.JOURNAL, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        try:
            os.write(fd, line)
            os.fsync(fd)
        finally:
            os.close(fd)


def _parquet_bytes(table: pa.Table) -> bytes:
    buf = io.BytesIO()
    pq.write_table(table, buf, compression="zstd")
    return buf.getvalue()


def _manifest_diff(a: Manifest, b: Manifest) -> str:
    da, db = a.model_dump(mode="json"), b.model_dump(mode="json")
    # The edits applied (`Manifest.edits`) change what a store holds, not how it is made.
    keys = [k for k in da if k not in ("created", "edits") and da[k] != db.get(k)]
    return ", ".join(f"{k} differs" for k in keys)


class StoreReader:
    """Random access to the cached targets of a store, by LeRobot global frame index.

    `lookup(indices)` returns the token mask `B V L` and the sparse object tokens `K D_T` (float32, in
    batch, camera and raster order: exactly the order of `mask.nonzero()`), which is what the alignment
    loss consumes. `dense(indices)` scatters them into `B V L D_T`.
    """

    _INDEX_COLUMNS = ["episode_index", "index", "camera", "token_mask", "token_offset", "token_count"]

    def __init__(self, root: str | Path):
        self.root = Path(root)
        self.manifest = read_manifest(self.root)
        entries, _ = read_journal(self.root)
        self.done = done_episodes(entries)
        self.cameras = list(self.manifest.cameras)
        self.n_tokens = self.manifest.student_grid.tokens_per_camera
        self.dim = self.manifest.teacher.dim
        self._load_index()
        self._packs: dict[int, Any] = {}

    def _load_index(self) -> None:
        n_cam = len(self.cameras)
        idx, ep, off, cnt, bits = [], [], [], [], []
        for e in sorted(self.done):
            path = self.root / layout.episode_path("frames", e)
            t = pq.read_table(path, columns=self._INDEX_COLUMNS)
            cams = t.column("camera").to_pylist()
            if cams != self.cameras * (t.num_rows // n_cam):
                raise StoreError(f"{path}: camera order differs from the manifest's {self.cameras}")
            idx.append(t.column("index").to_numpy()[::n_cam])
            ep.append(np.full(t.num_rows // n_cam, e, np.int64))
            off.append(t.column("token_offset").to_numpy().reshape(-1, n_cam))
            cnt.append(t.column("token_count").to_numpy().reshape(-1, n_cam))
            bits.append(
                np.frombuffer(b"".join(t.column("token_mask").to_pylist()), np.uint8).reshape(
                    -1, n_cam, (self.n_tokens + 7) // 8
                )
            )
        nb = (self.n_tokens + 7) // 8
        self._index = np.concatenate(idx) if idx else np.zeros(0, np.int64)
        order = np.argsort(self._index, kind="stable")
        self._index = self._index[order]
        if len(self._index) and (np.diff(self._index) == 0).any():
            raise StoreError(f"{self.root}: a global frame index appears in two episodes")
        self._episode = (np.concatenate(ep) if ep else np.zeros(0, np.int64))[order]
        self._offset = (np.concatenate(off) if off else np.zeros((0, n_cam), np.int64))[order]
        self._count = (np.concatenate(cnt) if cnt else np.zeros((0, n_cam), np.int32))[order]
        self._bits = (np.concatenate(bits) if bits else np.zeros((0, n_cam, nb), np.uint8))[order]

    def __len__(self) -> int:
        return len(self._index)

    @property
    def indices(self) -> np.ndarray:
        """Global frame indices this store has targets for, sorted."""
        return self._index

    def __getstate__(self):
        # Token packs are memory maps: each process opens its own.
        state = self.__dict__.copy()
        state["_packs"] = {}
        return state

    def _pack(self, episode: int):
        handle = self._packs.get(episode)
        if handle is None:
            handle = safe_open(self.root / layout.episode_path("tokens", episode), framework="numpy")
            self._packs[episode] = handle
        return handle

    def rows_of(self, indices: Sequence[int] | np.ndarray) -> np.ndarray:
        indices = np.asarray(indices, dtype=np.int64)
        pos = np.searchsorted(self._index, indices)
        ok = (
            (pos < len(self._index)) & (self._index[np.minimum(pos, len(self._index) - 1)] == indices)
            if len(self._index)
            else np.zeros(len(indices), bool)
        )
        if not ok.all():
            missing = indices[~ok][:5].tolist()
            raise KeyError(
                f"{self.root}: no cached targets for global frame index {missing} (not annotated, or the "
                "store belongs to another dataset)"
            )
        return pos

    def lookup(self, indices: Sequence[int] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """-> (mask `B V L` bool, tokens `K D_T` float32) for global frame `indices` (`B`)."""
        pos = self.rows_of(indices)
        bits = self._bits[pos]  # B V nbytes
        mask = np.unpackbits(bits, axis=-1, bitorder="little", count=self.n_tokens).astype(bool)
        chunks = []
        for p in pos:
            e = int(self._episode[p])
            for v in range(len(self.cameras)):
                c = int(self._count[p, v])
                if c:
                    chunks.append(self._read(e, int(self._offset[p, v]), c))
        tokens = np.concatenate(chunks) if chunks else np.zeros((0, self.dim), np.float32)
        return mask, tokens

    def dense(self, indices: Sequence[int] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """-> (targets `B V L D_T` float32, zero where no object token; mask `B V L`)."""
        mask, tokens = self.lookup(indices)
        out = np.zeros(mask.shape + (self.dim,), np.float32)
        out[mask] = tokens
        return out, mask

    def _read(self, episode: int, offset: int, count: int) -> np.ndarray:
        pack = self._pack(episode)
        tok = pack.get_slice("tokens")[offset : offset + count]
        if self.manifest.token_pack.dtype == "int8":
            return codec.dequantize_int8(tok, pack.get_slice("scales")[offset : offset + count])
        return tok.astype(np.float32)

    def subtasks(self, episode: int) -> EpisodeSubtasks:
        return EpisodeSubtasks.model_validate_json(
            (self.root / layout.episode_path("subtasks", episode)).read_text()
        )

    def rows(self, episode: int) -> pa.Table:
        return pq.read_table(self.root / layout.episode_path("frames", episode))
