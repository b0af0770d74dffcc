"""Checkpoints in lerobot-train's layout, written atomically, and what `--resume` reads back.

```
RUN/checkpoints/000004/
  pretrained_model/     config.json, model.safetensors (pi0_align, projector included), policy_pre/postprocessor*
  training_state/       lerobot's optimizer_state.safetensors, optimizer_param_groups.json, scheduler_state.json,
                        rng_state.safetensors, training_step.json; ours: data_state.json, ema.safetensors
  train_config.json     the resolved TrainConfig
RUN/checkpoints/last -> 000004
```
A checkpoint is written under `000004.tmp/` and renamed into place, and `last` is swapped by renaming a new
link over it, so a run killed mid-save leaves the previous checkpoint intact and `last` pointing at it.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import torch

from sam3d.errors import UserError
from sam3d.schemas.fileio import atomic_write_json, replace_dir

CHECKPOINTS = "checkpoints"
LAST = "last"
PRETRAINED = "pretrained_model"
STATE = "training_state"
DATA_STATE = "data_state.json"
RANK_RNG = "rng_state_rank{rank}.safetensors"
EMA_FILE = "ema.safetensors"
TRAIN_CONFIG = "train_config.json"


class RunDirError(UserError, ValueError):
    """The run folder does not hold what the command needs (no checkpoint to resume, or a run already there)."""


def step_dir(run: Path, step: int) -> Path:
    return run / CHECKPOINTS / f"{step:06d}"


def tmp_dir(run: Path, step: int) -> Path:
    """Where checkpoint `step` is assembled before its rename into place."""
    final = step_dir(run, step)
    return final.with_name(final.name + ".tmp")


def begin_checkpoint(run: Path, step: int) -> Path:
    """Main process: an empty assembly folder for checkpoint `step` (other ranks then add their RNG state)."""
    tmp = tmp_dir(run, step)
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / STATE).mkdir(parents=True)
    return tmp


def save_rank_rng(tmp: Path, rank: int) -> None:
    """Ranks > 0 keep their own RNG state (their noise differs from rank 0's); rank 0's is lerobot's file."""
    if rank > 0:
        from lerobot.utils.random_utils import flatten_dict, serialize_rng_state
        from safetensors.torch import save_file

        save_file(flatten_dict(serialize_rng_state()), str(tmp / STATE / RANK_RNG.format(rank=rank)))


def last_checkpoint(run: Path) -> Path | None:
    link = run / CHECKPOINTS / LAST
    return link.resolve() if link.exists() else None


def write_json(path: Path, obj: Any) -> None:
    atomic_write_json(path, obj, default=str)


def gather_state(model, optimizer, fsdp: bool) -> tuple[dict | None, dict | None]:
    """Full model and optimizer state dicts under FSDP (a collective: every rank calls it); None otherwise,
    where the unwrapped policy and the optimizer are saved directly."""
    if not fsdp:
        return None, None
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_state_dict

    return get_state_dict(model, optimizer, options=StateDictOptions(full_state_dict=True, cpu_offload=True))


def save_checkpoint(
    run: Path,
    step: int,
    *,
    policy,
    optimizer,
    scheduler,
    preprocessor,
    postprocessor,
    data_state: dict,
    train_config: dict,
    ema: dict[str, torch.Tensor] | None = None,
    model_state: dict | None = None,
    optim_state: dict | None = None,
    num_processes: int = 1,
) -> Path:
    """Write checkpoint `step` of `run` into its assembly folder (main process only, after `begin_checkpoint`),
    rename it into place and point `last` at it."""
    from lerobot.common.train_utils import save_training_state
    from safetensors.torch import save_file

    final, tmp = step_dir(run, step), tmp_dir(run, step)
    policy.save_pretrained(tmp / PRETRAINED, state_dict=model_state)
    preprocessor.save_pretrained(tmp / PRETRAINED)
    postprocessor.save_pretrained(tmp / PRETRAINED)
    save_training_state(
        tmp,
        step,
        optimizer,
        scheduler,
        num_processes=num_processes,
        batch_size=data_state.get(
            "batch_size_per_process", train_config["batch_size"]
        ),  # lerobot's: per process
        optim_state_dict=optim_state,
    )
    if ema is not None:
        save_file({k: v.detach().cpu().contiguous() for k, v in ema.items()}, str(tmp / STATE / EMA_FILE))
    write_json(tmp / STATE / DATA_STATE, data_state)
    write_json(tmp / TRAIN_CONFIG, train_config)
    replace_dir(tmp, final)
    link, new = run / CHECKPOINTS / LAST, run / CHECKPOINTS / f"{LAST}.tmp"
    if new.is_symlink() or new.exists():
        new.unlink()
    new.symlink_to(final.name)
    os.replace(new, link)
    return final


def load_training_state(
    ckpt: Path, optimizer, scheduler, model=None, fsdp: bool = False, rank: int = 0, world: int = 1
) -> dict:
    """Restore optimizer, scheduler and RNG states from `ckpt` (RNG last: call this right before the loop)
    and return its data state (step, micro-batches consumed, ...)."""
    from lerobot.common.train_utils import load_training_state as lerobot_load
    from lerobot.optim.optimizers import load_optimizer_state_dict
    from lerobot.utils.random_utils import deserialize_rng_state, unflatten_dict
    from safetensors.torch import load_file

    data = json.loads((ckpt / STATE / DATA_STATE).read_text())
    if data.get("world_size", 1) != world:
        raise RunDirError(
            f"{ckpt}: written by {data.get('world_size', 1)} processes, resumed with {world}; the "
            "data position and the per-process RNG are per process, so resume with the same number"
        )
    lerobot_load(ckpt, optimizer, scheduler, load_optimizer=not fsdp)
    if rank > 0:
        deserialize_rng_state(unflatten_dict(load_file(str(ckpt / STATE / RANK_RNG.format(rank=rank)))))
    if fsdp:
        from torch.distributed.checkpoint.state_dict import StateDictOptions, set_optimizer_state_dict

        full = load_optimizer_state_dict(ckpt / STATE)
        set_optimizer_state_dict(model, optimizer, full, options=StateDictOptions(full_state_dict=True))
    return data


def load_ema(ckpt: Path) -> dict[str, torch.Tensor] | None:
    from safetensors.torch import load_file

    path = ckpt / STATE / EMA_FILE
    return load_file(str(path)) if path.is_file() else None
