"""A training run's setup before step 1: its inputs checked before anything is written, then the run folder,
the accelerator, the policy and the data. `loop.setup` calls these in order.

Before anything is written, the store is verified against its journal (sha256 of every file, or the quick
mode's headers only), its completeness against the dataset (or, allow_incomplete, the unfinished episodes
left out of sampling) and its manifest against the policy and the dataset.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from sam3d.errors import UserError
from sam3d.schemas.manifest import Manifest
from sam3d.schemas.store import read_journal, rejected_episodes
from sam3d.train import checkpoint as ckpt_io
from sam3d.train.join import CheckedStoreReader, TargetJoin
from sam3d.train.keys import key_map, renamed
from sam3d.train.policy.configuration_pi0_align import PI0AlignConfig
from sam3d.train.policy.modeling_pi0_align import (
    BASE_INIT_MAY_MISS,
    PI0AlignPolicy,
    load_weights,
    resolve_weights_file,
)
from sam3d.train.presets import TINY_TOKENIZER, TrainConfig
from sam3d.train.sampling import EpochSampler, SeededItems, color_jitter
from sam3d.train.store_checks import (
    Verified,
    check_store,
    dataset_meta_of,
    dataset_root,
    open_checked_store,
    policy_cameras,
    read_store_manifest,
    training_episodes,
    verify_for_training,
)
from sam3d.train.tiny import make_tiny_tokenizer


class SetupError(UserError, ValueError):
    """The requested training setup cannot run here (the message says why)."""


@dataclass(frozen=True)
class Inputs:
    """A run's inputs, checked: where it goes (and the checkpoint it resumes), the store and its dataset,
    the policy config they fit, and the episodes trained on."""

    run_dir: Path
    resume_from: Path | None
    manifest: Manifest
    ds_meta: Any
    policy_cfg: PI0AlignConfig
    episodes: list[int]
    left_out: list[int]  # without targets, not sampled (allow_incomplete)
    verified: Verified
    store: CheckedStoreReader


def check_inputs(cfg: TrainConfig) -> Inputs:
    """The run folder, then store + dataset checked against the policy before anything heavy, cheapest check
    first; the hashing last of them. Nothing is written."""
    run_dir = Path(cfg.out)
    resume_from = resolve_run_dir(run_dir, cfg)
    manifest = read_store_manifest(Path(cfg.cache))
    ds_meta = dataset_meta_of(cfg.cache, manifest)
    if resume_from is not None:
        policy_cfg = PI0AlignConfig.from_pretrained(resume_from / ckpt_io.PRETRAINED)
    else:
        policy_cfg = build_policy_config(cfg, manifest, ds_meta, run_dir)
    check_store(manifest, policy_cfg, ds_meta)
    episodes, left_out = training_episodes(cfg.cache, ds_meta, cfg.allow_incomplete)
    if resume_from is not None:
        then = json.loads((run_dir / ckpt_io.TRAIN_CONFIG).read_text()).get("store", {}).get("episodes")
        if then is not None and then != episodes:
            raise ckpt_io.RunDirError(
                f"{run_dir}: the run trained on episodes {then}, the store now has {episodes} finished; the "
                "data order would change mid-run, so start a new run (another --out) on the grown store"
            )
    # Every process checks the store; one hashes it (the others would only read the same bytes again).
    rank0 = os.environ.get("RANK", "0") == "0"
    verified = verify_for_training(cfg.cache, cfg.verify if rank0 else "quick", progress=rank0)
    store = open_checked_store(cfg.cache)
    check_store(manifest, policy_cfg, ds_meta, store)
    return Inputs(run_dir, resume_from, manifest, ds_meta, policy_cfg, episodes, left_out, verified, store)


def resolve_run_dir(run_dir: Path, cfg: TrainConfig) -> Path | None:
    """The checkpoint to resume from (None for a fresh run); refuses to mix two runs in one folder."""
    last = ckpt_io.last_checkpoint(run_dir)
    if not cfg.resume:
        if last is not None or (run_dir / ckpt_io.CHECKPOINTS).exists():
            raise ckpt_io.RunDirError(
                f"{run_dir} already holds a training run; pass --resume to continue it "
                "or choose another --out"
            )
        return None
    if last is None:
        raise ckpt_io.RunDirError(
            f"{run_dir}: no checkpoint to resume ({run_dir / ckpt_io.CHECKPOINTS / 'last'})"
        )
    saved = json.loads((last / ckpt_io.TRAIN_CONFIG).read_text())
    now = cfg.to_dict()
    defaults = TrainConfig().to_dict()  # a run saved before a field existed had its default
    # Only the length of the run may change on resume (and the flag itself, and how the store is checked).
    diff = [
        k
        for k in now
        if k not in ("steps", "resume", "verify")
        and json.dumps(saved.get(k, defaults[k]), default=str) != json.dumps(now[k], default=str)
    ]
    if diff:
        raise ckpt_io.RunDirError(
            f"{last}: the run was started with other settings ({', '.join(diff)} differ); "
            "resume with the same preset and options"
        )
    return last


def build_policy_config(cfg: TrainConfig, manifest, ds_meta, run_dir: Path) -> PI0AlignConfig:
    """A fresh `pi0_align` config: cameras in the store's order, state and action from the dataset."""
    from lerobot.utils.constants import ACTION, OBS_STATE
    from lerobot.utils.feature_utils import dataset_to_policy_features

    # Dataset keys as pi0 takes them (train/keys.py); the cameras in lerobot's order for this dataset.
    keys = key_map(manifest, ds_meta.camera_keys)
    feats = dataset_to_policy_features(renamed(ds_meta.features, keys))
    cams = [keys.get(k, k) for k in policy_cameras(manifest, ds_meta)]
    inputs = {
        k: feats[k] for k in cams if k in feats
    }  # a store camera the dataset lacks: check_store says so
    inputs[OBS_STATE] = feats[OBS_STATE]
    p = cfg.policy
    for what, ft, most in (
        ("state", feats[OBS_STATE], p.max_state_dim),
        ("action", feats[ACTION], p.max_action_dim),
    ):
        if ft.shape[0] > most:
            raise SetupError(
                f"the dataset's {what} has {ft.shape[0]} values; this preset's pi0 takes at most {most} "
                f"(max_{what}_dim): use a preset with a larger one (pi0_libero: 32)"
            )
    # The tiny preset's local tokenizer is written into the run folder once the store has been checked.
    tokenizer = (
        str((run_dir / "tokenizer").resolve()) if p.tokenizer_name == TINY_TOKENIZER else p.tokenizer_name
    )
    return PI0AlignConfig(
        input_features=inputs,
        output_features={ACTION: feats[ACTION]},
        device="cpu",
        chunk_size=p.chunk_size,
        n_action_steps=p.n_action_steps,
        max_state_dim=p.max_state_dim,
        max_action_dim=p.max_action_dim,
        image_resolution=(p.image_resolution, p.image_resolution),
        tokenizer_max_length=p.tokenizer_max_length,
        empty_cameras=p.empty_cameras,
        gradient_checkpointing=cfg.gradient_checkpointing,
        optimizer_lr=cfg.lr,
        optimizer_betas=cfg.betas,
        optimizer_eps=cfg.eps,
        optimizer_weight_decay=cfg.weight_decay,
        optimizer_grad_clip_norm=cfg.clip_norm,
        scheduler_warmup_steps=cfg.warmup_steps,
        scheduler_decay_steps=cfg.decay_steps,
        scheduler_decay_lr=cfg.lr_end,
        align_layer=p.align_layer,
        align_alpha=p.align_alpha,
        align_reduction=p.align_reduction,
        teacher_dim=p.teacher_dim,
        projector_hidden_dim=p.projector_hidden_dim,
        align_cameras=[keys.get(c, c) for c in manifest.cameras],
        tokenizer_name=tokenizer,
        tiny=p.tiny,
    )


def make_accelerator(cfg: TrainConfig):
    """One process, or DDP under `torchrun`/`accelerate launch` (FSDP2 with `fsdp=True`); refuses a setup
    that would silently run as another."""
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs

    if cfg.ema_decay is not None and cfg.fsdp:
        raise SetupError("EMA is kept on full (unsharded) weights; use it without --fsdp")
    fsdp = None
    if cfg.fsdp:
        from accelerate import FullyShardedDataParallelPlugin

        # lerobot's joint pass calls the Gemma layers' sub-modules, never a decoder layer's forward, so the
        # shard units are modules whose forward does run: SigLIP layers and the Gemma MLPs (most weights).
        fsdp = FullyShardedDataParallelPlugin(
            fsdp_version=2,
            auto_wrap_policy="transformer_based_wrap",
            reshard_after_forward=True,
            transformer_cls_names_to_wrap=["SiglipEncoderLayer", "GemmaMLP"],
            state_dict_type="FULL_STATE_DICT",
        )
    accelerator = Accelerator(
        fsdp_plugin=fsdp,
        step_scheduler_with_optimizer=False,
        # Unused by both losses: pi0's untied LM heads; DDP must not wait for their gradients.
        kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=True)],
        cpu=not torch.cuda.is_available(),
    )
    if cfg.fsdp and accelerator.distributed_type.name != "FSDP":
        # accelerate quietly falls back to DDP (or one process) where FSDP can't run; say so instead.
        raise SetupError(
            f"--fsdp needs CUDA processes under torchrun/accelerate launch; this is "
            f"{accelerator.distributed_type.name} on {accelerator.device}"
        )
    return accelerator


def per_process_batch(cfg: TrainConfig, world: int) -> int:
    """The batch size is global (openpi's): each of `world` processes takes batch_size / world."""
    if cfg.batch_size % world:
        raise SetupError(
            f"--batch-size {cfg.batch_size} is the global batch (openpi's): {world} processes cannot share it "
            f"evenly; use a multiple of {world}"
        )
    return cfg.batch_size // world


def start_run_folder(cfg: TrainConfig, inputs: Inputs, accelerator) -> None:
    """The run folder (and the tiny preset's tokenizer in it), made by the main process; the first write."""
    if accelerator.is_main_process:
        inputs.run_dir.mkdir(parents=True, exist_ok=True)
        if inputs.resume_from is None and cfg.policy.tokenizer_name == TINY_TOKENIZER:
            tokenizer = make_tiny_tokenizer(list(inputs.ds_meta.tasks.index), cfg.policy.tiny.vocab_size)
            tokenizer.save_pretrained(inputs.policy_cfg.tokenizer_name)
    accelerator.wait_for_everyone()


def make_policy(cfg: TrainConfig, inputs: Inputs, accelerator):
    """-> (the policy with its starting weights, its preprocessor, its postprocessor). Seeds the RNG: the
    same initialisation on every process, then each process its own noise and flow times."""
    from lerobot.utils.random_utils import set_seed

    from sam3d.train.policy.processor_pi0_align import make_pi0_align_pre_post_processors

    policy_cfg, resume_from = inputs.policy_cfg, inputs.resume_from
    policy_cfg.device = accelerator.device.type
    # What can fail for want of a file (the tokenizer, the base weights) fails before the model is built.
    try:
        stats = renamed(inputs.ds_meta.stats, key_map(inputs.manifest, inputs.ds_meta.camera_keys))
        preprocessor, postprocessor = make_pi0_align_pre_post_processors(policy_cfg, stats)
    except OSError as e:
        raise SetupError(
            f"tokenizer {policy_cfg.tokenizer_name!r} cannot be loaded ({e}); download it first "
            "(the PaliGemma tokenizer is gated on the hub) or use a local folder"
        ) from e
    if resume_from is None and cfg.init is not None:
        resolve_weights_file(cfg.init)
    set_seed(cfg.seed)  # the same initialisation on every process
    policy = PI0AlignPolicy(policy_cfg)
    if resume_from is not None:
        load_weights(policy, resume_from / ckpt_io.PRETRAINED)
    elif cfg.init is not None:
        # Every base weight pi0 uses must load; only the new projector (and pi0's unused LM heads) may be
        # missing from a pi0 checkpoint.
        load_weights(policy, cfg.init, allow_missing=BASE_INIT_MAY_MISS, fix_keys=True)
    set_seed(cfg.seed + accelerator.process_index)  # but each process its own noise and flow times
    return policy, preprocessor, postprocessor


def make_data(cfg: TrainConfig, inputs: Inputs, accelerator, per_process: int):
    """-> (the dataset, its sampler, the DataLoader joining the targets, batches per epoch per process)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds_meta, store = inputs.ds_meta, inputs.store
    fps = ds_meta.fps
    action_key = inputs.manifest.source.action_key
    dataset = LeRobotDataset(
        ds_meta.repo_id,
        root=dataset_root(store.root, store.manifest),
        video_backend="pyav",
        delta_timestamps={action_key: [i / fps for i in inputs.policy_cfg.action_delta_indices]},
        image_transforms=color_jitter() if cfg.color_jitter else None,
        # Episodes without targets, or rejected, are not sampled at all (never trained on the action loss
        # alone).
        episodes=inputs.episodes if len(inputs.episodes) < ds_meta.total_episodes else None,
    )
    sampler = EpochSampler(len(dataset), cfg.seed, accelerator.process_index, accelerator.num_processes)
    loader = torch.utils.data.DataLoader(
        SeededItems(dataset, cfg.seed),
        batch_size=per_process,
        sampler=sampler,
        drop_last=True,
        collate_fn=TargetJoin(
            store, ds_meta.has_language_columns, rename=key_map(inputs.manifest, ds_meta.camera_keys)
        ),
        num_workers=cfg.num_workers,
        persistent_workers=cfg.num_workers > 0,
        pin_memory=accelerator.device.type == "cuda",
        # Its own generator: creating an iterator must not draw from the global RNG (the noise's).
        generator=torch.Generator().manual_seed(cfg.seed),
    )
    per_epoch = len(sampler.order(0)) // per_process
    if per_epoch == 0:
        raise SetupError(f"{len(sampler.order(0))} frames per process, less than one batch of {per_process}")
    return dataset, sampler, loader, per_epoch


def resolved_config(cfg: TrainConfig, accelerator, inputs: Inputs, frames_sampled: int) -> dict:
    """The config as it ran, written beside the checkpoints: the options, the processes, and the store."""
    store, m = inputs.store, inputs.store.manifest
    return {
        **cfg.to_dict(),
        "world_size": accelerator.num_processes,
        "batch_size_per_process": cfg.batch_size // accelerator.num_processes,
        "effective_batch_size": cfg.batch_size * cfg.grad_accum,
        "device": str(accelerator.device),
        "mixed_precision": "bf16 autocast" if cfg.bf16 else "fp32",
        "store": {
            "root": str(Path(store.root).resolve()),
            "format_version": m.format_version,
            "cameras": list(m.cameras),
            # pi0's image inputs in order (lerobot's order for this dataset), as the batch names them.
            "camera_order": list(inputs.policy_cfg.camera_keys),
            "key_map": key_map(m, inputs.ds_meta.camera_keys),
            "teacher": m.teacher.name,
            "teacher_dim": m.teacher.dim,
            "frames_with_targets": len(store),
            "dataset_frames": inputs.ds_meta.total_frames,
            "verify": inputs.verified.to_dict(),
            "episodes": inputs.episodes,  # the dataset episodes trained on
            "episodes_left_out": inputs.left_out,  # without targets, not sampled (--allow-incomplete)
            # marked rejected in the journal by `sam3d annotate --edits`: not sampled
            "episodes_rejected": rejected_episodes(read_journal(store.root)[0]),
            # absent from the dataset's local copy when it was annotated: not sampled
            "episodes_absent": list(m.source.absent_episodes),
            "frames_sampled": frames_sampled,
        },
    }
