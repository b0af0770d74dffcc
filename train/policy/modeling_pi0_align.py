"""`PI0AlignPolicy`: lerobot's `PI0Policy` with the alignment loss, by a hook and a projector (pi0 not forked).

Capture: a forward pre-hook on `language_model.layers[m].input_layernorm` (on `language_model.norm` when m is
the last layer) receives the residual stream after layer m, `B (P*L + lang) D_S`, P camera slots of L image
tokens each. lerobot's training pass calls the decoder layers' sub-modules directly, so a hook on the layer
itself never fires; the pre-hook fires once per forward, and twice more during backward under gradient
checkpointing (recomputation), and also at inference. It is therefore armed only inside the training
`forward` and keeps the first capture. At inference nothing of this runs: `select_action` and
`predict_action_chunk` are pi0's own, and the projector is ignored (and dropped by `sam3d export`).

Batch keys (joined by `sam3d.train.join.TargetJoin` in `sam3d train`'s DataLoader, or by the preprocessor's
`AlignTargetJoinStep` under `lerobot-train --policy.align_store=DIR`; named `observation.*` so lerobot's
preprocessor keeps them): `observation.align.mask` `B V L` bool, the target object's tokens per aligned camera
(V = len(align_cameras), store order); `observation.align.tokens` `K D_T`, K = mask.sum(), in
`mask.nonzero()` order. With `align_alpha > 0` a batch without them is refused (`UnjoinedBatchError`, naming
`align_store`): it would train the action loss alone without a word. Cameras missing from the batch (lerobot
pads them with -1 images and a False mask) and frames whose mask is empty contribute nothing; an all-empty
joined batch gives 0, not NaN. `align_alpha = 0` trains plain pi0 and needs no targets.

Built by lerobot's `make_policy` (which passes the dataset's metadata) with `align_store` set, the policy
first checks the store against its journal and against itself and the dataset (`sam3d.train.
store_checks.prepare_store`), before the model is built and before step 1.
"""

from __future__ import annotations

from contextlib import nullcontext
from pathlib import Path

import torch
from lerobot.policies.pi0.modeling_pi0 import PI0Policy
from torch import Tensor, nn

from sam3d.errors import UserError
from sam3d.train.losses import masked_normalized_mse
from sam3d.train.policy.configuration_pi0_align import PI0AlignConfig
from sam3d.train.tiny import tiny_pi0

ALIGN_MASK = "observation.align.mask"
ALIGN_TOKENS = "observation.align.tokens"
PROJECTOR_PREFIX = "align_projector."
# transformers builds two language-model heads that pi0 never reads (neither training nor sampling); a base
# checkpoint saved with the embedding tied to its head may hold only one of the pair (lerobot's key fixes copy
# the head into `embed_tokens`, which *is* used and must load).
UNUSED_PI0_HEADS = (
    "model.paligemma_with_expert.paligemma.lm_head.",
    "model.paligemma_with_expert.gemma_expert.lm_head.",
)
# What initialising pi0_align from a base pi0 may leave at its random init: the new projector, the dead heads.
BASE_INIT_MAY_MISS = (PROJECTOR_PREFIX, *UNUSED_PI0_HEADS)


class WeightsMismatchError(UserError, ValueError):
    """A checkpoint does not hold exactly the weights the policy needs (the message lists what differs)."""


class UnjoinedBatchError(UserError, ValueError):
    """A training batch without the alignment targets reached a policy that is to align (align_alpha > 0)."""


def unjoined_message(config: PI0AlignConfig) -> str:
    return (
        f"this pi0_align batch has no alignment targets ({ALIGN_MASK}, {ALIGN_TOKENS}), but align_alpha is "
        f"{config.align_alpha}: under lerobot-train pass --policy.align_store=DIR (the feature store written "
        "by `sam3d annotate`) so the preprocessor joins them, or --policy.align_alpha=0 to train plain pi0"
    )


def make_projector(d_student: int, hidden: int, d_teacher: int) -> nn.Sequential:
    """LayerNorm -> Linear -> GELU -> Linear (Spatial Forcing's, Xavier-uniform weights and zero biases)."""
    proj = nn.Sequential(
        nn.LayerNorm(d_student), nn.Linear(d_student, hidden), nn.GELU(), nn.Linear(hidden, d_teacher)
    )
    for layer in (proj[1], proj[3]):
        nn.init.xavier_uniform_(layer.weight)
        nn.init.zeros_(layer.bias)
    return proj


class PI0AlignPolicy(PI0Policy):
    config_class = PI0AlignConfig
    name = "pi0_align"

    def __init__(self, config: PI0AlignConfig, dataset_meta=None, **kwargs):
        if config.align_store and dataset_meta is not None:
            # Built for training by lerobot's factory: the store must verify and fit before anything heavy.
            from sam3d.train.store_checks import prepare_store

            prepare_store(config.align_store, config, dataset_meta, verify=config.align_verify)
        # A tiny config needs lerobot's hard-coded sizes swapped while pi0 is built (train/tiny.py).
        with tiny_pi0(config.tiny) if config.tiny is not None else nullcontext():
            super().__init__(config, **kwargs)
        lm = self.language_model
        depth = len(lm.layers)
        if not 1 <= config.align_layer <= depth:
            raise ValueError(f"align_layer {config.align_layer} is outside this Gemma's layers 1..{depth}")
        self.align_projector = make_projector(
            lm.config.hidden_size, config.projector_hidden_dim, config.teacher_dim
        )
        self.align_projector.to(next(self.model.parameters()).device)
        target = lm.layers[config.align_layer].input_layernorm if config.align_layer < depth else lm.norm
        self._armed = False
        self._captured: Tensor | None = None
        self._hook = target.register_forward_pre_hook(self._capture)

    @property
    def language_model(self) -> nn.Module:
        return self.model.paligemma_with_expert.paligemma.model.language_model

    def _capture(self, module: nn.Module, args: tuple) -> None:
        # First call of the training forward only: later calls are gradient-checkpoint recomputations
        # (same values, no new graph) or inference passes.
        if self._armed and self._captured is None:
            self._captured = args[0]

    def compute_losses(
        self, batch: dict[str, Tensor], reduction: str = "mean"
    ) -> tuple[Tensor, Tensor, dict]:
        """-> (action flow-matching loss, alignment loss, pi0's loss dict). Both losses carry gradients."""
        self._captured, self._armed = None, True
        try:
            flow, info = super().forward(batch, reduction=reduction)
        finally:
            self._armed = False
        hidden, self._captured = self._captured, None
        if hidden is None:
            raise RuntimeError(
                f"the layer-{self.config.align_layer} hook did not fire in the training forward"
            )
        if ALIGN_MASK not in batch:
            if self.config.align_alpha > 0:
                raise UnjoinedBatchError(unjoined_message(self.config))
            return flow, flow.new_zeros(()), info
        return flow, self.align_loss(hidden, batch), info

    def align_loss(self, hidden: Tensor, batch: dict[str, Tensor]) -> Tensor:
        """hidden `B S D_S` (the captured residual stream); targets from `batch`, see the module docstring."""
        n_tok = self.config.tokens_per_camera
        # Prefix slots follow lerobot's `_preprocess_images`: present cameras in config order, then the missing.
        present = [k for k in self.config.image_features if k in batch]
        mask = batch[ALIGN_MASK].to(hidden.device, torch.bool)  # B V L
        tokens = batch[ALIGN_TOKENS].to(hidden.device)  # K D_T
        cams = self.config.aligned_cameras
        if mask.shape[1:] != (len(cams), n_tok):
            raise ValueError(
                f"align mask {tuple(mask.shape)} does not fit {len(cams)} cameras x {n_tok} tokens"
            )
        keep = [v for v, c in enumerate(cams) if c in present]
        if len(keep) < len(cams):
            # A camera absent from this batch has no image tokens: drop its targets (order is preserved).
            tok_cam = mask.nonzero()[:, 1]
            tokens = tokens[torch.isin(tok_cam, torch.tensor(keep, device=tok_cam.device))]
            mask = mask[:, keep]
        slots = [present.index(cams[v]) for v in keep]
        image = hidden[:, : len(present) * n_tok].unflatten(1, (len(present), n_tok))[:, slots]  # B V' L D_S
        # The projector is per token, so projecting only the object tokens is exact and skips the rest.
        picked = image[mask]  # K D_S
        weight = self.align_projector[1].weight
        pred = self.align_projector(picked.to(weight.dtype))  # K D_T
        ones = torch.ones(1, pred.shape[0], dtype=torch.bool, device=pred.device)
        return masked_normalized_mse(pred[None], tokens, ones, reduction=self.config.align_reduction)

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        flow, align, info = self.compute_losses(batch, reduction=reduction)
        loss = flow + self.config.align_alpha * align  # L = L_action + alpha * L_align
        info["flow_loss"] = float(flow.detach().mean())
        info["align_loss"] = float(align.detach())
        info["loss"] = float(loss.detach().mean())
        return loss, info

    @classmethod
    def from_pretrained(
        cls, pretrained_name_or_path: str | Path, *, config: PI0AlignConfig | None = None, **kwargs
    ) -> PI0AlignPolicy:
        """Load a `pi0_align` checkpoint; every weight, projector included, must be in it (no silent random)."""
        from lerobot.configs import PreTrainedConfig

        path = Path(pretrained_name_or_path)
        if config is None:
            config = PreTrainedConfig.from_pretrained(path, **kwargs)
        if not isinstance(config, PI0AlignConfig):
            raise WeightsMismatchError(f"{path}: a '{config.type}' checkpoint, not 'pi0_align'")
        dataset_meta = kwargs.get("dataset_meta")
        policy = cls(config, dataset_meta=dataset_meta)
        if dataset_meta is not None:
            # lerobot-train's `--policy.pretrained_path`: base pi0 weights (or a pi0_align run) to train from;
            # only the projector and pi0's unused heads may be missing, as `sam3d train --init`.
            load_weights(policy, path, allow_missing=BASE_INIT_MAY_MISS, fix_keys=True)
            return policy
        load_weights(policy, path)
        policy.eval()
        return policy


def resolve_weights_file(name_or_path: str | Path) -> Path:
    """`model.safetensors` of a local checkpoint directory, or of a hub repo already in the local HF cache."""
    path = Path(name_or_path)
    if path.is_dir():
        file = path / "model.safetensors"
        if not file.is_file():
            raise WeightsMismatchError(f"{path}: no model.safetensors (is this a saved pi0 checkpoint?)")
        return file
    if path.exists():
        raise WeightsMismatchError(f"{path}: expected a checkpoint directory holding model.safetensors")
    try:
        from huggingface_hub import hf_hub_download

        return Path(hf_hub_download(str(name_or_path), "model.safetensors"))
    except Exception as e:  # offline, gated, missing: never fall back to random weights
        raise WeightsMismatchError(
            f"cannot get the weights of {name_or_path!r} ({type(e).__name__}: {e}); pass a local checkpoint "
            "directory, or download it first with `huggingface-cli download`"
        ) from e


def load_weights(
    policy: nn.Module, name_or_path: str | Path, allow_missing: tuple[str, ...] = (), fix_keys: bool = False
) -> None:
    """Copy a pi0 / pi0_align checkpoint into `policy`. Every parameter and buffer of `policy` must be
    provided except those under `allow_missing` prefixes, nothing may be left over, and every shape must
    match; otherwise `WeightsMismatchError` lists the differences. `fix_keys` applies lerobot's renames for
    checkpoints converted from openpi. (lerobot's own `from_pretrained` prints
    and returns a randomly initialised model when the weights can't be resolved, and loads non-strictly.)"""
    from safetensors.torch import load_file

    file = resolve_weights_file(name_or_path)
    state = load_file(str(file))
    # Base pi0 checkpoints (openpi's converter, the hub's lerobot/pi0_base) may need lerobot's key fixes and
    # the "model." prefix, as PI0Policy.from_pretrained applies; pi0_align's projector lives beside "model.".
    if fix_keys and isinstance(policy, PI0Policy):
        state = policy._fix_pytorch_state_dict_keys(state, policy.config)
    state = {k if k.startswith(("model.", PROJECTOR_PREFIX)) else f"model.{k}": v for k, v in state.items()}
    own = policy.state_dict()
    wrong_shape = [
        f"{k}: checkpoint {tuple(v.shape)} vs policy {tuple(own[k].shape)}"
        for k, v in state.items()
        if k in own and v.shape != own[k].shape
    ]
    missing = sorted(k for k in own if k not in state and not k.startswith(allow_missing))
    unexpected = sorted(k for k in state if k not in own)
    if wrong_shape or missing or unexpected:
        parts = []
        for label, keys in (
            ("shape mismatches", wrong_shape),
            ("missing", missing),
            ("unexpected", unexpected),
        ):
            if keys:
                parts.append(f"{len(keys)} {label} (e.g. {', '.join(keys[:3])})")
        raise WeightsMismatchError(f"{file}: does not match this policy's architecture: {'; '.join(parts)}")
    policy.load_state_dict(state, strict=False)
