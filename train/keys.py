"""The dataset's feature keys as pi0 takes them.

A store keeps the dataset's own keys (`image`, `wrist_image`, `state`, `actions` in openpi's LIBERO
layout). lerobot's policy pipeline keeps only `observation.*` keys of a batch and pi0 reads
`observation.state` and `action`, so training renames: a camera outside `observation.` becomes
`observation.images.<key>`, the store's state and action features (`manifest.source.state_key` /
`action_key`) become `observation.state` / `action` (and `<action>_is_pad`, lerobot's padding flag,
`action_is_pad`). This is what lerobot-train's `--rename_map` does for such datasets. The cameras keep
the dataset's feature order: the order lerobot's `make_policy` gives pi0's `config.image_features`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from sam3d.schemas.manifest import Manifest

OBS_PREFIX, OBS_IMAGES, OBS_STATE, ACTION = (
    "observation.",
    "observation.images",
    "observation.state",
    "action",
)


def key_map(manifest: Manifest, camera_keys) -> dict[str, str]:
    """dataset key -> policy key, for the keys that change (empty for a dataset in lerobot's own names)."""
    out = {c: f"{OBS_IMAGES}.{c}" for c in camera_keys if not c.startswith(OBS_PREFIX)}
    state, action = manifest.source.state_key, manifest.source.action_key
    if state != OBS_STATE:
        out[state] = OBS_STATE
    if action != ACTION:
        out[action] = ACTION
        out[f"{action}_is_pad"] = f"{ACTION}_is_pad"
    return out


def renamed(d: Mapping[str, Any], keys: Mapping[str, str]) -> dict[str, Any]:
    """`d` with its keys renamed (features, stats, a batch); the order of `d` is kept."""
    return {keys.get(k, k): v for k, v in d.items()}
