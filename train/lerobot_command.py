"""`sam3d train --print-lerobot-command`: the `lerobot-train` command line of the same run.

The policy is the `pi0_align` plugin (found through `--policy.discover_packages_path`), every `PolicySpec`
field and the optimiser/schedule go in as `--policy.*` options (lerobot trains with the policy's own
optimiser and scheduler presets), and `--policy.align_store` makes lerobot's preprocessor join the targets
(`sam3d.train.policy.processor_pi0_align.AlignTargetJoinStep`) and the policy check the store before step 1.
What lerobot-train cannot express is said on stderr, not silently dropped.
"""

from __future__ import annotations

import hashlib
import shlex
from pathlib import Path

from sam3d.schemas.fileio import cache_root
from sam3d.train.presets import TINY_TOKENIZER, TrainConfig

PLUGIN = "sam3d.train.policy"


def _value(v) -> str:
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, (list, tuple)):
        return "[" + ",".join(_value(x) for x in v) + "]"
    return str(v)


def tiny_tokenizer_dir(tasks: list[str], vocab_size: int) -> Path:
    """The tiny preset's tokenizer for these tasks, saved once under the cache (content-addressed): a
    lerobot-train run needs it as a folder before it starts, and `--out` must not exist yet for lerobot."""
    from sam3d.train.tiny import make_tiny_tokenizer

    key = hashlib.sha256(repr((sorted(tasks), vocab_size)).encode()).hexdigest()[:16]
    path = cache_root() / "tokenizers" / f"tiny-{key}"
    if not (path / "tokenizer.json").is_file():
        from sam3d.schemas.fileio import atomic_dir

        with atomic_dir(path) as tmp:
            make_tiny_tokenizer(tasks, vocab_size).save_pretrained(tmp)
    return path


def lerobot_command(cfg: TrainConfig) -> tuple[list[str], list[str]]:
    """-> (the `lerobot-train` argv, notes on what it trains differently)."""
    from sam3d.train.store_checks import dataset_meta_of, dataset_root, read_store_manifest

    store = Path(cfg.cache).resolve()
    manifest = read_store_manifest(store)
    ds_meta = dataset_meta_of(store, manifest)
    p = cfg.policy
    tokenizer = p.tokenizer_name
    if tokenizer == TINY_TOKENIZER:
        tokenizer = str(tiny_tokenizer_dir(list(ds_meta.tasks.index), p.tiny.vocab_size))
    policy = {
        "type": "pi0_align",
        "discover_packages_path": PLUGIN,
        "align_store": str(store),
        "align_verify": cfg.verify,
        "device": "cuda" if p.tiny is None else "cpu",
        "push_to_hub": False,
        "align_layer": p.align_layer,
        "align_alpha": p.align_alpha,
        "align_reduction": p.align_reduction,
        "teacher_dim": p.teacher_dim,
        "projector_hidden_dim": p.projector_hidden_dim,
        "align_cameras": list(manifest.cameras),
        "chunk_size": p.chunk_size,
        "n_action_steps": p.n_action_steps,
        "max_state_dim": p.max_state_dim,
        "max_action_dim": p.max_action_dim,
        "image_resolution": [p.image_resolution, p.image_resolution],
        "tokenizer_max_length": p.tokenizer_max_length,
        "empty_cameras": p.empty_cameras,
        "tokenizer_name": tokenizer,
        "gradient_checkpointing": cfg.gradient_checkpointing,
        "dtype": "bfloat16" if cfg.bf16 else "float32",
        "optimizer_lr": cfg.lr,
        "optimizer_betas": list(cfg.betas),
        "optimizer_eps": cfg.eps,
        "optimizer_weight_decay": cfg.weight_decay,
        "optimizer_grad_clip_norm": cfg.clip_norm,
        "scheduler_warmup_steps": cfg.warmup_steps,
        "scheduler_decay_steps": cfg.decay_steps,
        "scheduler_decay_lr": cfg.lr_end,
    }
    if p.tiny is not None:
        policy |= {f"tiny.{k}": v for k, v in vars(p.tiny).items()}
    if cfg.init is not None:
        policy["pretrained_path"] = cfg.init
    args = [
        "lerobot-train",
        f"--dataset.repo_id={manifest.source.repo_id or 'local/dataset'}",
        f"--dataset.root={dataset_root(store, manifest).resolve()}",
        "--dataset.video_backend=pyav",
        *_episodes_option(store, ds_meta),
        *(f"--policy.{k}={_value(v)}" for k, v in policy.items()),
        f"--output_dir={Path(cfg.out).resolve()}",
        f"--steps={cfg.steps}",
        f"--batch_size={cfg.batch_size}",
        f"--num_workers={cfg.num_workers}",
        f"--seed={cfg.seed}",
        f"--log_freq={cfg.log_every}",
        f"--save_freq={cfg.save_every or cfg.steps}",
        "--wandb.enable=false",
    ]
    notes = [
        "lerobot's --batch_size is per process: under `accelerate launch` with W processes pass "
        f"{cfg.batch_size}/W to keep this global batch",
        "lerobot's cosine schedule shortens warmup and decay when --steps is below the decay steps",
    ]
    if cfg.ema_decay is not None:
        notes.append(f"lerobot-train keeps no EMA (this run: {cfg.ema_decay})")
    if cfg.color_jitter:
        notes.append("colour jitter: lerobot's --dataset.image_transforms differ from openpi's; not set")
    if cfg.grad_accum != 1:
        notes.append(f"lerobot-train has no gradient accumulation (this run: {cfg.grad_accum})")
    if cfg.allow_incomplete:
        notes.append("lerobot-train trains on complete stores only (no --allow-incomplete)")
    from sam3d.train.keys import key_map

    renames = key_map(manifest, ds_meta.camera_keys)
    if renames:
        pairs = ", ".join(f"{a} -> {b}" for a, b in renames.items())
        notes.append(
            f"this dataset's keys are not lerobot's own names ({pairs}): lerobot-train's --rename_map needs "
            "a pretrained checkpoint and lerobot chunks only a feature named `action`; `sam3d train` renames "
            "them itself"
        )
    return args, notes


def _episodes_option(store: Path, ds_meta) -> list[str]:
    """`--dataset.episodes=[...]` when the journal marks episodes rejected (`sam3d annotate --edits`) or
    the manifest records episodes absent from a partial local copy: lerobot-train then samples the others
    only."""
    from sam3d.schemas.store import read_journal, rejected_episodes
    from sam3d.train.store_checks import read_store_manifest, training_episodes

    absent = read_store_manifest(store).source.absent_episodes
    if not rejected_episodes(read_journal(store)[0]) and not absent:
        return []
    return [f"--dataset.episodes={_value(training_episodes(store, ds_meta, hint='')[0])}"]


def format_command(args: list[str]) -> str:
    return " ".join(shlex.quote(a) for a in args)
