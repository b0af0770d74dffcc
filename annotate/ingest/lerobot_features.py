"""Which features of a LeRobot dataset are its cameras, its state and its action: found by what they are,
not by their name, so `image` / `wrist_image` / `state` / `actions` (openpi's LIBERO layout),
`observation.image` (pusht) and `observation.images.*` are all read.

* Cameras: every `video` or `image` feature with an image shape (H W 3 or 3 H W), in the dataset's feature
  order: the order lerobot's `dataset_to_policy_features` gives pi0's `config.image_features`, so the
  student sees the cameras in the order `lerobot-train` would feed them.
* State: `observation.state`, then `state`, then the only float vector of the state role (a key under
  `observation.` or containing "state"). Action: `action`, then `actions`, then the only float vector
  containing "action". `--camera-keys`, `--state-key` and `--action-key` override the choice.

Every choice carries its reason, which `sam3d ingest inspect` prints.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from sam3d.annotate.ingest.base import IngestError

STATE_KEYS = ("observation.state", "state")
ACTION_KEYS = ("action", "actions")
# Columns lerobot's writer adds to every dataset (lerobot.utils.constants.DEFAULT_FEATURES): never a role.
BOOKKEEPING = ("timestamp", "frame_index", "episode_index", "index", "task_index")
FLOAT_DTYPES = ("float32", "float64", "float16")


@dataclass(frozen=True)
class FeatureChoice:
    """The dataset keys of the cameras (in the dataset's order), state and action, and why each."""

    cameras: tuple[str, ...]
    state: str
    action: str
    why: dict[str, str] = field(default_factory=dict)  # "cameras" / "state" / "action" -> reason

    def to_dict(self) -> dict:
        return {"cameras": list(self.cameras), "state": self.state, "action": self.action, "why": self.why}


def is_camera(ft: Mapping) -> bool:
    shape = tuple(ft.get("shape") or ())
    return ft.get("dtype") in ("video", "image") and len(shape) == 3 and (shape[-1] == 3 or shape[0] == 3)


def is_float_vector(ft: Mapping) -> bool:
    return ft.get("dtype") in FLOAT_DTYPES and len(tuple(ft.get("shape") or ())) == 1


def choose_features(
    features: Mapping[str, Mapping],
    *,
    camera_keys: Sequence[str] | None = None,
    state_key: str | None = None,
    action_key: str | None = None,
    file: object = None,
) -> FeatureChoice:
    """The cameras, state and action of a dataset with these `features` (info.json's), or an IngestError
    naming the dataset's features and the option that decides."""
    why: dict[str, str] = {}
    cams = [k for k, ft in features.items() if is_camera(ft)]
    if camera_keys:
        bad = [k for k in camera_keys if k not in cams]
        if bad:
            raise IngestError(
                f"--camera-keys {bad[0]}: not a camera feature of the dataset (cameras: "
                f"{', '.join(cams) or 'none'})",
                file=file,
            )
        chosen = [k for k in cams if k in set(camera_keys)]  # the dataset's order, as pi0 takes them
        why["cameras"] = "--camera-keys, in the dataset's feature order"
    else:
        chosen = cams
        why["cameras"] = "every video/image feature with an image shape, in the dataset's feature order"
    if not chosen:
        raise IngestError(
            f"no camera: no feature of dtype video or image with an H x W x 3 shape (features: "
            f"{', '.join(features)})",
            file=file,
        )
    state = _role(features, "state", state_key, STATE_KEYS, _is_state_name, why, file)
    action = _role(features, "action", action_key, ACTION_KEYS, lambda k: "action" in k.lower(), why, file)
    if state == action:
        raise IngestError(f"state and action are the same feature {state!r}: pass --state-key / --action-key")
    return FeatureChoice(tuple(chosen), state, action, why)


def _is_state_name(key: str) -> bool:
    low = key.lower()
    return ("state" in low or low.startswith("observation.")) and "action" not in low


def _role(features, role: str, given, names, fits, why: dict, file) -> str:
    option = f"--{role}-key"
    if given is not None:
        if given not in features:
            raise IngestError(
                f"{option} {given}: no such feature (features: {', '.join(features)})", file=file
            )
        if not is_float_vector(features[given]):
            raise IngestError(
                f"{option} {given}: not a float vector ({features[given].get('dtype')})", file=file
            )
        why[role] = option
        return given
    for name in names:
        if name in features and is_float_vector(features[name]):
            why[role] = f"named {name!r}"
            return name
    candidates = [k for k, ft in features.items() if k not in BOOKKEEPING and is_float_vector(ft) and fits(k)]
    if len(candidates) == 1:
        why[role] = f"the only float vector that looks like the {role}"
        return candidates[0]
    vectors = [k for k, ft in features.items() if k not in BOOKKEEPING and is_float_vector(ft)]
    found = f"{len(candidates)} candidates ({', '.join(candidates)})" if candidates else "none"
    raise IngestError(
        f"no {role} feature: looked for {' / '.join(names)}, then the only float vector of that role "
        f"({found}); pass {option} with one of the float vectors: {', '.join(vectors) or 'none'}",
        file=file,
    )


def feature_names(names) -> tuple[str, ...] | None:
    """info.json's `names` of a vector: a list, {"motors": [...]}, or a list nested one list deep."""
    if isinstance(names, dict):
        names = next(iter(names.values()), None)
    if isinstance(names, list) and names and all(isinstance(n, list) for n in names):
        names = [x for n in names for x in n]
    return tuple(str(n) for n in names) if isinstance(names, list) else None
