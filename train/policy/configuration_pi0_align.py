"""`pi0_align`: lerobot's pi0 plus an object-centric representation-alignment loss on layer-m image tokens.

A lerobot plugin policy: importing this module registers the config under `type = "pi0_align"`, and lerobot's
factory finds `PI0AlignPolicy` in the sibling `modeling_pi0_align` and `make_pi0_align_pre_post_processors`
in `processor_pi0_align` by naming convention, so `lerobot-train --policy.type=pi0_align` also works.

`align_alpha = 0` is the documented way to train the baseline (plain pi0's loss, no targets needed). With
`align_alpha > 0` every training batch must carry the joined targets: `sam3d train` joins them in its
DataLoader, `lerobot-train` through `align_store` (a processor step of this policy's preprocessor).

The training loss is `L = L_action + align_alpha * L_align` (composed in `PI0AlignPolicy.forward`), with
`L_align = train.losses.masked_normalized_mse` over the target object's tokens:

* reduction "sum" (default): squared distance of the L2-normalised projected student token and teacher
  token summed over the D_T channels (= 2 (1 - cos), in [0, 4]), averaged over every object token of the
  batch. `align_alpha = 0.25` here equals Spatial Forcing's 0.5 on (1 - cos).
* reduction "mean": additionally divided by D_T (`F.mse_loss` over the masked elements); multiply alpha by
  D_T to keep the same weight.

`align_layer = m` counts Gemma decoder layers from 1: the student feature is the residual stream after the
m-th layer (transformers' `hidden_states[m]`, before the final norm when m = depth), as Spatial Forcing's
layer 12 of 18. Gradients of `L_align` reach the vision tower and layers 1..m only.
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.configs import PreTrainedConfig
from lerobot.policies.pi0.configuration_pi0 import PI0Config

from sam3d.train.tiny import TinyPi0Spec

PALIGEMMA_TOKENIZER = "google/paligemma-3b-pt-224"


@PreTrainedConfig.register_subclass("pi0_align")
@dataclass
class PI0AlignConfig(PI0Config):
    # Gemma layer whose output is aligned (1-based; 12 of 18 as Spatial Forcing).
    align_layer: int = 12
    # Weight of the alignment loss; 0.25 with reduction "sum" == Spatial Forcing's 0.5 on (1 - cos).
    align_alpha: float = 0.25
    # "sum" over D_T (per-token 2(1-cos)) or "mean" over D_T; see the module docstring.
    align_reduction: str = "sum"
    # D_T: width of the cached teacher tokens (1024 for SAM 3D's DINOv2 ViT-L).
    teacher_dim: int = 1024
    # Projector LayerNorm(D_S) -> Linear(D_S, hidden) -> GELU -> Linear(hidden, D_T); SF uses 2048.
    projector_hidden_dim: int = 2048
    # Cameras that carry targets, in the store's order (its manifest's `cameras`); None = every camera.
    align_cameras: list[str] | None = None
    # Tokenizer for the language prompt: a hub id or a local directory (the tiny preset saves one).
    tokenizer_name: str = PALIGEMMA_TOKENIZER
    # Set for a tiny pi0 (tests, demo): the sizes lerobot's pi0 cannot express in its own config.
    tiny: TinyPi0Spec | None = None
    # The feature store whose targets `lerobot-train` joins into each batch (a processor step keyed by the
    # batch's `index`); checked against the policy and the dataset before step 1. `sam3d train` joins in its
    # DataLoader instead and leaves this None. Unset with align_alpha > 0, training refuses to start.
    align_store: str | None = None
    # How the store is checked before step 1: "full" (every file's sha256 against the journal) or "quick"
    # (files present, sizes and headers readable; no hashing).
    align_verify: str = "full"

    def __post_init__(self):
        super().__post_init__()
        if self.align_layer < 1:
            raise ValueError(f"align_layer counts Gemma layers from 1, got {self.align_layer}")
        if self.align_reduction not in ("sum", "mean"):
            raise ValueError(f"align_reduction must be 'sum' or 'mean', got {self.align_reduction!r}")
        if self.align_alpha < 0:
            raise ValueError(f"align_alpha must be >= 0, got {self.align_alpha}")
        if self.align_verify not in ("full", "quick"):
            raise ValueError(f"align_verify must be 'full' or 'quick', got {self.align_verify!r}")
        if self.image_resolution[0] % 14:
            raise ValueError(
                f"image_resolution {self.image_resolution} must be a multiple of SigLIP's patch 14"
            )

    @property
    def tokens_per_camera(self) -> int:
        return (self.image_resolution[0] // 14) ** 2

    @property
    def camera_keys(self) -> list[str]:
        """The policy's real cameras in prefix order (lerobot's `empty_camera_*` slots excluded)."""
        return [k for k in self.image_features if ".empty_camera_" not in k]

    @property
    def aligned_cameras(self) -> list[str]:
        return list(self.align_cameras) if self.align_cameras is not None else self.camera_keys
