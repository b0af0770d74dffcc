"""Step outputs on disk, so a rerun with a changed setting recomputes only what depends on it.

```
step_cache/<step>-v<version>-<config hash>/chunk-000/episode_000012-<input hash>.json
```
The folder is the (step, version, config hash) key; the input hash covers the source dataset's
fingerprint, the episode index and the digests of the upstream outputs the step read. So a changed
detector threshold misses the grounding cache (its config hash changed) but hits the subtasks cache, and
a changed prompt that yields the same subtasks still hits the grounding cache (same input digest).
An entry is JSON: `{"calls": {...}, "value": ...}`, where `calls` are the model invocations it took
(recorded so a summary counts them the same whether the entry was computed or reused). Written
atomically; a missing, unreadable or foreign entry is a miss.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sam3d.schemas.fileio import atomic_write, sha256_bytes
from sam3d.schemas.layout import chunk_of

DEFAULT_DIR = "step_cache"


def encode(obj: Any) -> bytes:
    """Canonical JSON bytes (sorted keys, no spaces), the same for equal values on every run."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


@dataclass(frozen=True)
class CacheEntry:
    value: Any
    calls: dict[str, int]
    digest: str  # sha256 of the encoded value: what downstream keys are built from


@dataclass(frozen=True)
class StepCache:
    root: Path

    @staticmethod
    def input_hash(fingerprint: str, episode_index: int, upstream: dict[str, str]) -> str:
        blob = encode({"source": fingerprint, "episode": episode_index, "upstream": upstream})
        return sha256_bytes(blob)[:16]

    def path(self, step_key: str, episode_index: int, input_hash: str) -> Path:
        return (
            Path(self.root)
            / step_key
            / f"chunk-{chunk_of(episode_index):03d}"
            / f"episode_{episode_index:06d}-{input_hash}.json"
        )

    def get(self, step_key: str, episode_index: int, input_hash: str) -> CacheEntry | None:
        path = self.path(step_key, episode_index, input_hash)
        try:
            data = json.loads(path.read_bytes())
            value, calls = data["value"], {str(k): int(v) for k, v in data["calls"].items()}
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            return None
        return CacheEntry(value, calls, sha256_bytes(encode(value)))

    def prepare(
        self, step_key: str, episode_index: int, input_hash: str, value: Any, calls: dict[str, int]
    ) -> tuple[Path, bytes, str]:
        """(path, file bytes, digest of the value) of an entry, for the caller to write (`put`, or the
        run's writer thread, before the episode's journal line)."""
        blob = encode(value)
        # == encode({"calls": calls, "value": value}) (keys sorted), without encoding the value twice
        data = b'{"calls":' + encode(calls) + b',"value":' + blob + b"}\n"
        return self.path(step_key, episode_index, input_hash), data, sha256_bytes(blob)

    def put(
        self, step_key: str, episode_index: int, input_hash: str, value: Any, calls: dict[str, int]
    ) -> str:
        path, data, dig = self.prepare(step_key, episode_index, input_hash, value, calls)
        atomic_write(path, data)
        return dig
