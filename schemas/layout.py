"""Where things live in a feature store. Names follow LeRobot's (zero-padded, chunks of 1000 episodes).

```
features/
  manifest.json                                     schemas.manifest.Manifest
  journal.jsonl                                     schemas.records.JournalEntry, one per line
  dataset/                                          LeRobot v3 copy of a bag/MCAP/CALVIN source
  subtasks/chunk-000/episode_000000.json            schemas.records.EpisodeSubtasks
  frames/chunk-000/episode_000000.parquet           rows of schemas.records.FRAME_ROWS_SCHEMA
  tokens/chunk-000/episode_000000.safetensors       the episode's object tokens (K x D_T)
```
"""

from __future__ import annotations

from pathlib import Path

CHUNK_SIZE = 1000
MANIFEST = "manifest.json"
JOURNAL = "journal.jsonl"
DATASET_DIR = "dataset"
SUBTASKS_PATH = "subtasks/chunk-{chunk:03d}/episode_{episode:06d}.json"
FRAMES_PATH = "frames/chunk-{chunk:03d}/episode_{episode:06d}.parquet"
TOKENS_PATH = "tokens/chunk-{chunk:03d}/episode_{episode:06d}.safetensors"
EPISODE_FILES = {"subtasks": SUBTASKS_PATH, "frames": FRAMES_PATH, "tokens": TOKENS_PATH}
TMP_SUFFIX = ".tmp"


def chunk_of(episode_index: int) -> int:
    return episode_index // CHUNK_SIZE


def episode_path(kind: str, episode_index: int) -> str:
    """Store-relative path of an episode's file of `kind` ('subtasks', 'frames' or 'tokens')."""
    if episode_index < 0:
        raise ValueError(f"episode_index must be >= 0, got {episode_index}")
    return EPISODE_FILES[kind].format(chunk=chunk_of(episode_index), episode=episode_index)


def episode_files(episode_index: int) -> dict[str, str]:
    return {kind: episode_path(kind, episode_index) for kind in EPISODE_FILES}


def parse_episode_path(path: str | Path) -> tuple[str, int]:
    """Inverse of `episode_path`: ('frames', 12) from 'frames/chunk-000/episode_000012.parquet'."""
    p = Path(path)
    kind = p.parts[0] if len(p.parts) == 3 else None
    if kind not in EPISODE_FILES or not p.stem.startswith("episode_"):
        raise ValueError(f"not an episode file of a store: {path}")
    episode = int(p.stem.removeprefix("episode_"))
    if episode_path(kind, episode) != p.as_posix():
        raise ValueError(f"not an episode file of a store: {path}")
    return kind, episode
