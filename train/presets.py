"""Training configs as frozen dataclasses, and the named presets `sam3d train --preset` picks from.

`batch_size` is global, as openpi's: under DDP each of W processes takes batch_size / W (refused when W does
not divide it), so a preset trains the same recipe on any number of processes.

`tiny` trains a tiny random-weight pi0 (train/tiny.py) with a tiny local tokenizer: seconds per step on a
CPU, for tests and the demo. `pi0_libero` mirrors openpi's `pi0_libero` recipe (batch 32, 30k steps,
action horizon 50, AdamW 0.9/0.95, cosine peak 2.5e-5 with 1k warmup to 2.5e-6, clip 1.0, EMA 0.99, bf16)
from `lerobot/pi0_base`, plus the alignment loss at Spatial Forcing's layer 12 of 18.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from sam3d.train.tiny import TinyPi0Spec

TINY_TOKENIZER = "tiny"  # build a tiny local tokenizer into the run folder


@dataclass(frozen=True)
class PolicySpec:
    """What goes into the `pi0_align` config (the rest comes from the dataset and the store)."""

    align_layer: int = 12
    align_alpha: float = 0.25
    align_reduction: str = "sum"
    teacher_dim: int = 1024
    projector_hidden_dim: int = 2048
    chunk_size: int = 50
    n_action_steps: int = 50
    max_state_dim: int = 32
    max_action_dim: int = 32
    image_resolution: int = 224
    tokenizer_max_length: int = 48
    empty_cameras: int = 0
    tokenizer_name: str = "google/paligemma-3b-pt-224"
    tiny: TinyPi0Spec | None = None


@dataclass(frozen=True)
class TrainConfig:
    cache: str = ""
    out: str = ""
    preset: str = "tiny"
    steps: int = 20
    resume: bool = False
    init: str | None = None  # base pi0 weights: a local checkpoint dir or a hub id; None = random init
    seed: int = 42
    batch_size: int = 4  # global, as openpi's: each of W processes takes batch_size / W
    grad_accum: int = 1
    num_workers: int = 0
    lr: float = 1e-3  # peak
    lr_end: float = 1e-4
    warmup_steps: int = 5
    decay_steps: int = 1000  # cosine length including warmup (optax's convention, as openpi)
    betas: tuple[float, float] = (0.9, 0.95)
    eps: float = 1e-8
    weight_decay: float = 1e-10
    clip_norm: float = 1.0
    ema_decay: float | None = None
    bf16: bool = False
    gradient_checkpointing: bool = False
    fsdp: bool = False
    color_jitter: bool = False
    log_every: int = 1
    save_every: int = 0  # 0: only at the end
    verify: str = "full"  # the store's check before step 1: "full" (sha256 of every file) or "quick"
    allow_incomplete: bool = False  # train on the store's finished episodes only, leave the rest out
    policy: PolicySpec = field(default_factory=PolicySpec)

    def __post_init__(self):
        if min(self.steps, self.batch_size, self.grad_accum, self.log_every) < 1:
            raise ValueError("steps, batch_size, grad_accum and log_every must be >= 1")
        if self.save_every < 0 or self.num_workers < 0:
            raise ValueError("save_every and num_workers must be >= 0")
        if self.verify not in ("full", "quick"):
            raise ValueError(f"verify must be 'full' or 'quick', got {self.verify!r}")
        if self.ema_decay is not None and not 0.0 < self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in (0, 1), got {self.ema_decay}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        d = dict(d)
        pol = dict(d.pop("policy"))
        tiny = pol.pop("tiny", None)
        d["betas"] = tuple(d["betas"])
        return cls(**d, policy=PolicySpec(**pol, tiny=TinyPi0Spec(**tiny) if tiny else None))


PRESETS: dict[str, TrainConfig] = {
    "tiny": TrainConfig(
        preset="tiny",
        policy=PolicySpec(
            align_layer=3,
            teacher_dim=64,
            projector_hidden_dim=64,
            chunk_size=10,
            n_action_steps=10,
            max_state_dim=8,
            max_action_dim=8,
            tokenizer_name=TINY_TOKENIZER,
            tiny=TinyPi0Spec(),
        ),
    ),
    "pi0_libero": TrainConfig(
        preset="pi0_libero",
        steps=30_000,
        init="lerobot/pi0_base",
        batch_size=32,
        num_workers=4,
        lr=2.5e-5,
        lr_end=2.5e-6,
        warmup_steps=1_000,
        decay_steps=30_000,
        ema_decay=0.99,
        bf16=True,
        gradient_checkpointing=True,
        color_jitter=True,
        log_every=50,
        save_every=5_000,
        # openpi feeds LIBERO's two cameras plus a masked empty right-wrist slot to pi0.
        policy=PolicySpec(empty_cameras=1),
    ),
}

# CALVIN's state is robot_obs, 15 values: the tiny recipe with room for it (`make reproduce-calvin SMOKE=1`).
PRESETS["tiny_calvin"] = dataclasses.replace(
    PRESETS["tiny"],
    preset="tiny_calvin",
    policy=dataclasses.replace(PRESETS["tiny"].policy, max_state_dim=16),
)


def preset(name: str, **overrides: Any) -> TrainConfig:
    """The named preset with `overrides`, each a TrainConfig or a PolicySpec field (None: the preset's)."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose from {', '.join(sorted(PRESETS))}")
    base = PRESETS[name]
    given = {k: v for k, v in overrides.items() if v is not None}
    policy_fields = {f.name for f in dataclasses.fields(PolicySpec)}
    policy = {k: given.pop(k) for k in list(given) if k in policy_fields}
    if policy:
        given["policy"] = dataclasses.replace(given.get("policy", base.policy), **policy)
    return dataclasses.replace(base, **given)
