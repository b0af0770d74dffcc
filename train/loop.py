"""`run(config)`: train `pi0_align` on a LeRobot dataset joined with a feature store. Read top to bottom:
setup (run folder, store and dataset checked against the policy, model, data, optimiser), the loop (one
optimiser step of `grad_accum` micro-batches; once in a while log and save), the end (loss curve).

Before step 1, and before anything is written, the store is verified against its journal (sha256 of every
file, or the quick mode's headers only), its completeness against the dataset (or, allow_incomplete, the
unfinished episodes left out of sampling) and its manifest against the policy and the dataset.

The batch size is global (openpi's): each of W processes takes batch_size / W.
One process, or DDP under `torchrun`/`accelerate launch` (FSDP2 with `fsdp=True`), bf16 autocast over fp32
master weights, gradient checkpointing, openpi's cosine schedule, optional EMA. A resumed run restores the
weights, optimiser, scheduler, EMA, RNG and data position, so it continues exactly as a straight run would.
"""

from __future__ import annotations

import math
import os
import time
from contextlib import nullcontext
from pathlib import Path

import torch

from sam3d.errors import UserError
from sam3d.train import checkpoint as ckpt_io
from sam3d.train.join import PackReadError, TargetJoin
from sam3d.train.metrics import Metrics, plot_loss_curve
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


def run(cfg: TrainConfig) -> Path:
    """Train as `cfg` says; returns the run folder."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.random_utils import set_seed
    from tqdm import tqdm

    from sam3d.train.policy.processor_pi0_align import make_pi0_align_pre_post_processors

    # ---- setup: the run folder, then store + dataset checked against the policy before anything heavy,
    # cheapest check first; the hashing last of them.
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
        import json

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
    if cfg.ema_decay is not None and cfg.fsdp:
        raise SetupError("EMA is kept on full (unsharded) weights; use it without --fsdp")
    accelerator = make_accelerator(cfg)
    if cfg.fsdp and accelerator.distributed_type.name != "FSDP":
        # accelerate quietly falls back to DDP (or one process) where FSDP can't run; say so instead.
        raise SetupError(
            f"--fsdp needs CUDA processes under torchrun/accelerate launch; this is "
            f"{accelerator.distributed_type.name} on {accelerator.device}"
        )
    world = accelerator.num_processes
    if cfg.batch_size % world:
        raise SetupError(
            f"--batch-size {cfg.batch_size} is the global batch (openpi's): {world} processes cannot share it "
            f"evenly; use a multiple of {world}"
        )
    per_process = cfg.batch_size // world
    # Only now, with the inputs known good, does anything get written.
    if accelerator.is_main_process:
        run_dir.mkdir(parents=True, exist_ok=True)
        if resume_from is None and cfg.policy.tokenizer_name == TINY_TOKENIZER:
            tokenizer = make_tiny_tokenizer(list(ds_meta.tasks.index), cfg.policy.tiny.vocab_size)
            tokenizer.save_pretrained(policy_cfg.tokenizer_name)
    accelerator.wait_for_everyone()
    main = accelerator.is_main_process
    log0 = tqdm.write if main else (lambda *_: None)  # rank-0 logging, one place
    log0(
        f"store {store.root}: {verified.mode} verification of {verified.episodes} episode(s) passed"
        + (
            f" ({verified.bytes_hashed / 1e9:.3f} GB hashed at {verified.gb_per_s:.2f} GB/s)"
            if verified.bytes_hashed
            else ""
        )
    )
    if left_out:
        log0(f"--allow-incomplete: training on episodes {episodes}; left out (no targets): {left_out}")
    policy_cfg.device = accelerator.device.type
    # What can fail for want of a file (the tokenizer, the base weights) fails before the model is built.
    try:
        preprocessor, postprocessor = make_pi0_align_pre_post_processors(policy_cfg, ds_meta.stats)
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

    fps = ds_meta.fps
    dataset = LeRobotDataset(
        ds_meta.repo_id,
        root=dataset_root(store.root, store.manifest),
        video_backend="pyav",
        delta_timestamps={"action": [i / fps for i in policy_cfg.action_delta_indices]},
        image_transforms=color_jitter() if cfg.color_jitter else None,
        # Episodes without targets are not sampled at all (never trained on the action loss alone).
        episodes=episodes if left_out else None,
    )
    sampler = EpochSampler(len(dataset), cfg.seed, accelerator.process_index, accelerator.num_processes)
    loader = torch.utils.data.DataLoader(
        SeededItems(dataset, cfg.seed),
        batch_size=per_process,
        sampler=sampler,
        drop_last=True,
        collate_fn=TargetJoin(store, ds_meta.has_language_columns),
        num_workers=cfg.num_workers,
        persistent_workers=cfg.num_workers > 0,
        pin_memory=accelerator.device.type == "cuda",
        # Its own generator: creating an iterator must not draw from the global RNG (the noise's).
        generator=torch.Generator().manual_seed(cfg.seed),
    )
    per_epoch = len(sampler.order(0)) // per_process
    if per_epoch == 0:
        raise SetupError(f"{len(sampler.order(0))} frames per process, less than one batch of {per_process}")

    optimizer = torch.optim.AdamW(
        policy.parameters(), lr=cfg.lr, betas=cfg.betas, eps=cfg.eps, weight_decay=cfg.weight_decay
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, openpi_schedule(cfg))
    model, optimizer = accelerator.prepare(policy, optimizer)
    ema = Ema(policy, cfg.ema_decay) if cfg.ema_decay is not None else None

    state = {"step": 0, "micro_batches": 0}
    if resume_from is not None:  # last: restoring the RNG must be the final thing before the loop
        rank, world = accelerator.process_index, accelerator.num_processes
        state = ckpt_io.load_training_state(resume_from, optimizer, scheduler, model, cfg.fsdp, rank, world)
        if ema is not None:
            ema.load(ckpt_io.load_ema(resume_from))
        log0(f"resumed from {resume_from} at step {state['step']}")
    step, consumed = state["step"], state["micro_batches"]
    if main:
        resolved = resolved_config(cfg, accelerator, store, ds_meta, verified, episodes, left_out)
        resolved["store"]["frames_sampled"] = len(dataset)
        ckpt_io.write_json(run_dir / ckpt_io.TRAIN_CONFIG, resolved)
    metrics = Metrics(run_dir, step, enabled=main)
    batches = iterate(loader, sampler, consumed, per_epoch, per_process)
    progress = tqdm(total=cfg.steps, initial=step, disable=not main, desc="train", dynamic_ncols=True)
    # bf16 compute over fp32 master weights. Our own autocast rather than Accelerator(mixed_precision=...):
    # accelerate's process-wide state refuses a second run with another precision in the same process.
    autocast = torch.autocast(accelerator.device.type, dtype=torch.bfloat16, enabled=cfg.bf16)
    model.train()

    # ---- the loop
    while step < cfg.steps:
        t0 = time.perf_counter()
        sums = {"flow_loss": 0.0, "align_loss": 0.0, "loss": 0.0}
        for micro in range(cfg.grad_accum):
            batch = preprocessor(next_batch(batches))
            last_micro = micro == cfg.grad_accum - 1
            # Gradients are all-reduced once per optimiser step, on the last micro-batch.
            with nullcontext() if last_micro else accelerator.no_sync(model):
                with autocast:
                    loss, info = model(batch)
                accelerator.backward(loss / cfg.grad_accum)
            for k in sums:
                sums[k] += info[k] / cfg.grad_accum
        grad_norm = accelerator.clip_grad_norm_(model.parameters(), cfg.clip_norm)
        lr = scheduler.get_last_lr()[0]
        optimizer.step()
        scheduler.step()
        optimizer.zero_grad(set_to_none=True)
        if ema is not None:
            ema.update()
        step, consumed = step + 1, consumed + cfg.grad_accum
        dt = time.perf_counter() - t0

        # ---- once in a while: log, save
        if step % cfg.log_every == 0 or step == cfg.steps:
            samples = cfg.batch_size * cfg.grad_accum
            # Each process saw its own shard of the batch: log the mean over processes (a collective).
            local = torch.tensor(list(sums.values()), dtype=torch.float64, device=accelerator.device)
            means = accelerator.reduce(local, "mean")
            values = dict(zip(sums, means.tolist(), strict=True))
            values |= {"grad_norm": float(grad_norm), "lr": lr, "samples_per_s": samples / dt}
            metrics.log(step, values)
            progress.set_postfix(flow=f"{values['flow_loss']:.4f}", align=f"{values['align_loss']:.4f}")
        progress.update(1)
        if (cfg.save_every and step % cfg.save_every == 0) or step == cfg.steps:
            model_state, optim_state = ckpt_io.gather_state(model, optimizer, cfg.fsdp)
            if main:
                ckpt_io.begin_checkpoint(run_dir, step)
            accelerator.wait_for_everyone()
            ckpt_io.save_rank_rng(ckpt_io.tmp_dir(run_dir, step), accelerator.process_index)
            accelerator.wait_for_everyone()
            if main:
                epoch, offset = divmod(consumed, per_epoch)
                path = ckpt_io.save_checkpoint(
                    run_dir,
                    step,
                    policy=accelerator.unwrap_model(model),
                    optimizer=optimizer,
                    scheduler=scheduler,
                    preprocessor=preprocessor,
                    postprocessor=postprocessor,
                    data_state={
                        "step": step,
                        "micro_batches": consumed,
                        "epoch": epoch,
                        "batch_in_epoch": offset,
                        "world_size": accelerator.num_processes,
                        "batch_size_per_process": per_process,
                    },
                    train_config=cfg.to_dict(),
                    ema=ema.state if ema else None,
                    model_state=model_state,
                    optim_state=optim_state,
                    num_processes=accelerator.num_processes,
                )
                log0(f"step {step}: checkpoint {path}")
            accelerator.wait_for_everyone()

    # ---- the end
    progress.close()
    metrics.close()
    if main:
        plot_loss_curve(run_dir)
    accelerator.end_training()
    return run_dir


class SetupError(UserError, ValueError):
    """The requested training setup cannot run here (the message says why)."""


def next_batch(batches):
    """The next batch; a token pack unreadable mid-run stops the run with its own message (a DataLoader
    worker re-raises it wrapped in its traceback)."""
    try:
        return next(batches)
    except PackReadError as e:
        text = str(e)
        raise PackReadError(text.rsplit("PackReadError: ", 1)[-1].strip()) from None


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
    import json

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

    feats = dataset_to_policy_features(ds_meta.features)
    inputs = {k: feats[k] for k in policy_cameras(manifest, ds_meta) if k in feats}
    inputs[OBS_STATE] = feats[OBS_STATE]
    p = cfg.policy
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
        align_cameras=list(manifest.cameras),
        tokenizer_name=tokenizer,
        tiny=p.tiny,
    )


def make_accelerator(cfg: TrainConfig):
    from accelerate import Accelerator
    from accelerate.utils import DistributedDataParallelKwargs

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
    return Accelerator(
        fsdp_plugin=fsdp,
        step_scheduler_with_optimizer=False,
        # Unused by both losses: pi0's untied LM heads; DDP must not wait for their gradients.
        kwargs_handlers=[DistributedDataParallelKwargs(find_unused_parameters=True)],
        cpu=not torch.cuda.is_available(),
    )


def openpi_schedule(cfg: TrainConfig):
    """openpi's `CosineDecaySchedule` (optax `warmup_cosine_decay_schedule`) as a LambdaLR factor: linear
    warmup from peak/(warmup+1) to the peak, then cosine to `lr_end` by `decay_steps` (warmup included)."""
    peak, end, warmup, decay = cfg.lr, cfg.lr_end, cfg.warmup_steps, cfg.decay_steps

    def factor(step: int) -> float:
        if step < warmup:
            init = peak / (warmup + 1)
            return (init + (peak - init) * step / warmup) / peak
        t = min(step - warmup, decay - warmup) / max(1, decay - warmup)
        return (end + (peak - end) * 0.5 * (1 + math.cos(math.pi * t))) / peak

    return factor


def iterate(loader, sampler: EpochSampler, consumed: int, per_epoch: int, batch_size: int):
    """Batches forever, starting after the first `consumed` micro-batches of this process."""
    epoch, offset = divmod(consumed, per_epoch)
    while True:
        sampler.set_position(epoch, offset * batch_size)
        yield from loader
        epoch, offset = epoch + 1, 0


class Ema:
    """Exponential moving average of the trainable weights (openpi's `ema_decay`), kept in fp32."""

    def __init__(self, policy: torch.nn.Module, decay: float):
        self.decay = decay
        self.params = {k: p for k, p in policy.named_parameters() if p.requires_grad}
        self.state = {k: p.detach().float().clone() for k, p in self.params.items()}

    @torch.no_grad()
    def update(self) -> None:
        keys = list(self.state)
        torch._foreach_lerp_(
            [self.state[k] for k in keys], [self.params[k].detach().float() for k in keys], 1.0 - self.decay
        )

    def load(self, state: dict[str, torch.Tensor] | None) -> None:
        if state is None or set(state) != set(self.state):
            raise ckpt_io.RunDirError("the checkpoint has no EMA weights matching this policy")
        for k, v in state.items():
            self.state[k].copy_(v)


def resolved_config(
    cfg: TrainConfig, accelerator, store, ds_meta, verified, episodes: list[int], left_out: list[int]
) -> dict:
    m = store.manifest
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
            "teacher": m.teacher.name,
            "teacher_dim": m.teacher.dim,
            "frames_with_targets": len(store),
            "dataset_frames": ds_meta.total_frames,
            "verify": verified.to_dict(),
            "episodes": episodes,  # the dataset episodes trained on
            "episodes_left_out": left_out,  # without targets, not sampled (--allow-incomplete)
        },
    }
