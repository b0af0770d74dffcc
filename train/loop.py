"""`run(config)`: train `pi0_align` on a LeRobot dataset joined with a feature store. Read top to bottom:
setup (run folder, store and dataset checked against the policy, model, data, optimiser: `setup`, with the
details in `run_setup`), the loop (`train_step`: one optimiser step of `grad_accum` micro-batches; once in a
while `log_step` and `save`), the end (loss curve).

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
import time
from collections.abc import Callable, Iterator
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from sam3d import console
from sam3d.train import checkpoint as ckpt_io
from sam3d.train.join import PackReadError
from sam3d.train.metrics import Metrics, plot_loss_curve
from sam3d.train.presets import TrainConfig
from sam3d.train.run_setup import (
    check_inputs,
    make_accelerator,
    make_data,
    make_policy,
    per_process_batch,
    resolved_config,
    start_run_folder,
)
from sam3d.train.sampling import EpochSampler


def run(cfg: TrainConfig) -> Path:
    """Train as `cfg` says; returns the run folder."""
    # ---- setup: inputs checked before anything is written, then the model, the data, the optimiser
    t = setup(cfg)
    step, consumed = t.start_step, t.start_micro_batches
    t.model.train()
    # Rank 0 shows the bar (a resumed run's eta counts only this run's steps); the others keep it silent.
    with console.progress("train", cfg.steps, "step", initial=step, enabled=t.main) as bar:
        # ---- the loop
        while step < cfg.steps:
            t0 = time.perf_counter()
            losses, grad_norm, lr = train_step(t)
            step, consumed = step + 1, consumed + cfg.grad_accum
            dt = time.perf_counter() - t0
            last_step = step == cfg.steps

            # ---- once in a while: log, save
            if step % cfg.log_every == 0 or last_step:
                values = log_step(t, step, losses, grad_norm, lr, dt)
                bar.update(status=f"flow {values['flow_loss']:.4f}, align {values['align_loss']:.4f}")
            bar.advance()
            if (cfg.save_every and step % cfg.save_every == 0) or last_step:
                save(t, step, consumed)

    # ---- the end
    t.metrics.close()
    if t.main:
        plot_loss_curve(t.run_dir)
    t.accelerator.end_training()
    return t.run_dir


@dataclass
class Training:
    """What `setup` made, for the loop: the prepared model and optimiser, the batches, where to log and save."""

    cfg: TrainConfig
    run_dir: Path
    accelerator: Any
    model: torch.nn.Module  # prepared by accelerate (DDP/FSDP-wrapped where distributed)
    optimizer: Any
    scheduler: Any
    ema: Ema | None
    preprocessor: Any
    postprocessor: Any
    batches: Iterator[dict]
    autocast: Any
    per_epoch: int  # micro-batches per epoch, per process
    per_process: int  # the per-process batch size
    metrics: Metrics
    log0: Callable[[str], None]
    start_step: int
    start_micro_batches: int

    @property
    def main(self) -> bool:
        return self.accelerator.is_main_process


def setup(cfg: TrainConfig) -> Training:
    """Everything before step 1, in order: the inputs checked (cheapest check first, the hashing last of
    them), only then the run folder written, then the model, the data and the optimiser; a resumed run's
    state restored last."""
    inputs = check_inputs(cfg)
    accelerator = make_accelerator(cfg)
    per_process = per_process_batch(cfg, accelerator.num_processes)
    # Only now, with the inputs known good, does anything get written.
    start_run_folder(cfg, inputs, accelerator)
    main = accelerator.is_main_process
    log0 = console.say if main else (lambda *_: None)  # rank-0 logging, one place
    log0(f"store {inputs.store.root}: {inputs.verified.summary()}")
    if inputs.left_out:
        log0(
            f"--allow-incomplete: training on episodes {inputs.episodes}; left out (no targets): {inputs.left_out}"
        )
    policy, preprocessor, postprocessor = make_policy(cfg, inputs, accelerator)
    dataset, sampler, loader, per_epoch = make_data(cfg, inputs, accelerator, per_process)
    optimizer = torch.optim.AdamW(
        policy.parameters(), lr=cfg.lr, betas=cfg.betas, eps=cfg.eps, weight_decay=cfg.weight_decay
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, openpi_schedule(cfg))
    model, optimizer = accelerator.prepare(policy, optimizer)
    ema = Ema(policy, cfg.ema_decay) if cfg.ema_decay is not None else None

    state = {"step": 0, "micro_batches": 0}
    if inputs.resume_from is not None:  # last: restoring the RNG must be the final thing before the loop
        rank, world = accelerator.process_index, accelerator.num_processes
        state = ckpt_io.load_training_state(
            inputs.resume_from, optimizer, scheduler, model, cfg.fsdp, rank, world
        )
        if ema is not None:
            ema.load(ckpt_io.load_ema(inputs.resume_from))
        log0(f"resumed from {inputs.resume_from} at step {state['step']}")
    step, consumed = state["step"], state["micro_batches"]
    if main:
        resolved = resolved_config(cfg, accelerator, inputs, frames_sampled=len(dataset))
        ckpt_io.write_json(inputs.run_dir / ckpt_io.TRAIN_CONFIG, resolved)
    return Training(
        cfg=cfg,
        run_dir=inputs.run_dir,
        accelerator=accelerator,
        model=model,
        optimizer=optimizer,
        scheduler=scheduler,
        ema=ema,
        preprocessor=preprocessor,
        postprocessor=postprocessor,
        batches=iterate(loader, sampler, consumed, per_epoch, per_process),
        # bf16 compute over fp32 master weights. Our own autocast rather than Accelerator(mixed_precision=...):
        # accelerate's process-wide state refuses a second run with another precision in the same process.
        autocast=torch.autocast(accelerator.device.type, dtype=torch.bfloat16, enabled=cfg.bf16),
        per_epoch=per_epoch,
        per_process=per_process,
        metrics=Metrics(inputs.run_dir, step, enabled=main),
        log0=log0,
        start_step=step,
        start_micro_batches=consumed,
    )


def train_step(t: Training) -> tuple[dict[str, float], torch.Tensor, float]:
    """One optimiser step of `grad_accum` micro-batches; -> (this process's losses, the gradient norm before
    clipping, the step's learning rate). The loss is the policy's: L = L_action + alpha * L_align."""
    cfg, accelerator, model = t.cfg, t.accelerator, t.model
    losses = {"flow_loss": 0.0, "align_loss": 0.0, "loss": 0.0}
    for micro in range(cfg.grad_accum):
        batch = t.preprocessor(next_batch(t.batches))
        last_micro = micro == cfg.grad_accum - 1
        # Gradients are all-reduced once per optimiser step, on the last micro-batch.
        with nullcontext() if last_micro else accelerator.no_sync(model):
            with t.autocast:
                loss, info = model(batch)
            accelerator.backward(loss / cfg.grad_accum)
        for k in losses:
            losses[k] += info[k] / cfg.grad_accum
    grad_norm = accelerator.clip_grad_norm_(model.parameters(), cfg.clip_norm)
    lr = t.scheduler.get_last_lr()[0]
    t.optimizer.step()
    t.scheduler.step()
    t.optimizer.zero_grad(set_to_none=True)
    if t.ema is not None:
        t.ema.update()
    return losses, grad_norm, lr


def log_step(t: Training, step: int, losses: dict[str, float], grad_norm, lr: float, dt: float) -> dict:
    """The step's losses (the mean over processes), gradient norm, learning rate and throughput, into the
    run's metrics (rank 0 writes them); -> the values logged. A collective: every process calls it."""
    samples = t.cfg.batch_size * t.cfg.grad_accum
    # Each process saw its own shard of the batch: log the mean over processes (a collective).
    local = torch.tensor(list(losses.values()), dtype=torch.float64, device=t.accelerator.device)
    means = t.accelerator.reduce(local, "mean")
    values = dict(zip(losses, means.tolist(), strict=True))
    values |= {"grad_norm": float(grad_norm), "lr": lr, "samples_per_s": samples / dt}
    t.metrics.log(step, values)
    return values


def save(t: Training, step: int, consumed: int) -> None:
    """A checkpoint at `step`: weights, optimiser, scheduler, EMA, every process's RNG and the data position
    (`consumed` micro-batches). A collective: every process calls it; the main process writes it."""
    accelerator = t.accelerator
    model_state, optim_state = ckpt_io.gather_state(t.model, t.optimizer, t.cfg.fsdp)
    if t.main:
        ckpt_io.begin_checkpoint(t.run_dir, step)
    accelerator.wait_for_everyone()
    ckpt_io.save_rank_rng(ckpt_io.tmp_dir(t.run_dir, step), accelerator.process_index)
    accelerator.wait_for_everyone()
    if t.main:
        epoch, offset = divmod(consumed, t.per_epoch)
        path = ckpt_io.save_checkpoint(
            t.run_dir,
            step,
            policy=accelerator.unwrap_model(t.model),
            optimizer=t.optimizer,
            scheduler=t.scheduler,
            preprocessor=t.preprocessor,
            postprocessor=t.postprocessor,
            data_state={
                "step": step,
                "micro_batches": consumed,
                "epoch": epoch,
                "batch_in_epoch": offset,
                "world_size": accelerator.num_processes,
                "batch_size_per_process": t.per_process,
            },
            train_config=t.cfg.to_dict(),
            ema=t.ema.state if t.ema else None,
            model_state=model_state,
            optim_state=optim_state,
            num_processes=accelerator.num_processes,
        )
        t.log0(f"step {step}: checkpoint {path}")
    accelerator.wait_for_everyone()


def next_batch(batches):
    """The next batch; a token pack unreadable mid-run stops the run with its own message (a DataLoader
    worker re-raises it wrapped in its traceback)."""
    try:
        return next(batches)
    except PackReadError as e:
        text = str(e)
        raise PackReadError(text.rsplit("PackReadError: ", 1)[-1].strip()) from None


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
