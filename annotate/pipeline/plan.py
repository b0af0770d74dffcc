"""Which episodes a run annotates: a range of the dataset (`--episodes START:STOP`), one shard of it
(`--shard RANK/WORLD`, for job arrays), minus what the store's journal already lists as done."""

from __future__ import annotations

import re
from dataclasses import dataclass

from sam3d.errors import UserError


class PlanError(UserError, ValueError):
    """A bad --episodes or --shard value; the message says what was given and what is expected."""


@dataclass(frozen=True)
class EpisodeRange:
    """Episodes `start <= e < stop` (Python slice semantics; `stop=None` is the end of the dataset)."""

    start: int = 0
    stop: int | None = None

    @classmethod
    def parse(cls, text: str) -> EpisodeRange:
        """'0:100', '5:', ':20' or a single episode '7'."""
        m = re.fullmatch(r"\s*(\d*)\s*(?::\s*(\d*)\s*)?", text or "")
        if not m or (m.group(1) == "" and m.group(2) is None):
            raise PlanError(f"--episodes {text!r}: expected START:STOP (e.g. 0:100), START: or one index N")
        start = int(m.group(1)) if m.group(1) else 0
        if m.group(2) is None:  # a single index
            return cls(start, start + 1)
        stop = int(m.group(2)) if m.group(2) else None
        if stop is not None and stop <= start:
            raise PlanError(f"--episodes {text!r}: STOP ({stop}) must be greater than START ({start})")
        return cls(start, stop)

    def select(self, available: list[int], origin: str) -> list[int]:
        chosen = [e for e in available if e >= self.start and (self.stop is None or e < self.stop)]
        if not chosen:
            have = f"{available[0]}..{available[-1]}" if available else "none"
            raise PlanError(
                f"--episodes {self}: no episode of {origin} in that range (the dataset has episodes {have})"
            )
        return chosen

    def __str__(self) -> str:
        return f"{self.start}:{'' if self.stop is None else self.stop}"


@dataclass(frozen=True)
class Shard:
    """Shard `rank` of `world`: every `world`-th episode of the selection, starting at position `rank`
    (round-robin, so long and short episodes spread evenly over the shards)."""

    rank: int = 0
    world: int = 1

    @classmethod
    def parse(cls, text: str) -> Shard:
        m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", text or "")
        if not m:
            raise PlanError(f"--shard {text!r}: expected RANK/WORLD with 0 <= RANK < WORLD, e.g. 0/4")
        rank, world = int(m.group(1)), int(m.group(2))
        if world < 1 or not 0 <= rank < world:
            raise PlanError(
                f"--shard {text!r}: expected RANK/WORLD with 0 <= RANK < WORLD (RANK counts from 0)"
            )
        return cls(rank, world)

    def select(self, episodes: list[int]) -> list[int]:
        return episodes[self.rank :: self.world]

    def __str__(self) -> str:
        return f"{self.rank}/{self.world}"
