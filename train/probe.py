"""Frozen-representation probe: how well can the cached 3-D targets be read off a policy's layer-m features?

The whole VLA is frozen. Its layer-m image tokens `S` (the residual stream after Gemma layer m, image-token
positions only, `B (V*L) D_S`) are computed once for sampled frames of the store's episodes; only a 2-layer
MLP `D_S -> hidden -> D_T` (GELU) is trained to predict the teacher targets `T` on the target object's tokens,
with the alignment's own loss (`sam3d.train.losses.masked_normalized_mse`, reduction "sum": per token 2 (1 - cos)).
The features enter the probe as they are (`feature_norm="none"`, the default); "token" applies a parameter-free
LayerNorm per token (the view the alignment projector's own LayerNorm takes), "channel" standardises each
channel with train-split statistics. Channel standardisation blows up near-constant channels of a trained
model and overfits on small stores (measured on the fixture store), hence not the default. Episodes are split into probe-train and held-out sets; the reported probe loss is on the held-out episodes.
Lower = the 3-D prior is more linearly-ish recoverable (the paper's comparison: baseline pi0 vs aligned).

Features are read by a forward pre-hook on `language_model.layers[m].input_layernorm` (`language_model.norm`
for the last layer) during pi0's prefix pass (images + language; the action expert is not run). Prefix tokens
never attend to the action suffix in pi0, so these are the same values the training pass aligns.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from sam3d.errors import UserError
from sam3d.schemas.fileio import atomic_path
from sam3d.train.losses import masked_normalized_mse


class ProbeError(UserError, ValueError):
    """Bad probe input: the store, the dataset or a policy do not fit together (the message says how)."""


@dataclass(frozen=True)
class ProbeConfig:
    policies: tuple[tuple[str, Path], ...]  # (name, checkpoint folder)
    cache: Path
    out: Path
    dataset: Path | None = None  # default: the store's manifest source.dataset_root
    layer: int | None = None  # default: the first pi0_align policy's align_layer
    holdout: float = 0.25
    steps: int = 400
    hidden: int = 1024
    max_frames: int = 2000  # per split
    token_batch: int = 4096
    frame_batch: int = 8
    lr: float = 1e-3
    seed: int = 0
    device: str = "auto"
    curve_points: int = 20
    feature_norm: str = "none"  # none | token | channel


FEATURE_NORMS = ("none", "token", "channel")


def split_episodes(episodes: list[int], holdout: float, seed: int) -> tuple[list[int], list[int]]:
    """-> (probe-train episodes, held-out episodes), disjoint, at least one in each; a pure function of seed."""
    eps = sorted(episodes)
    if len(eps) < 2:
        raise ProbeError(
            f"the store has {len(eps)} finished episode(s); the probe needs >= 2 (train + held-out)"
        )
    n_held = min(len(eps) - 1, max(1, round(holdout * len(eps))))
    perm = np.random.default_rng(seed).permutation(len(eps))
    held = sorted(eps[i] for i in perm[:n_held])
    return [e for e in eps if e not in held], held


def target_module(language_model: nn.Module, layer: int) -> nn.Module:
    """The module whose input is the residual stream after decoder layer `layer` (1-based)."""
    depth = len(language_model.layers)
    if not 1 <= layer <= depth:
        raise ProbeError(f"layer {layer} is outside this Gemma's layers 1..{depth}")
    return language_model.layers[layer].input_layernorm if layer < depth else language_model.norm


@torch.no_grad()
def layer_image_tokens(policy, batch: dict[str, Any], layer: int) -> tuple[torch.Tensor, list[str]]:
    """-> (image tokens after layer m, `B P L D_S`, P = the present cameras' prefix slots; those cameras in slot
    order). `batch` is the policy preprocessor's output."""
    from lerobot.policies.pi0.modeling_pi0 import make_att_2d_masks, prepare_attention_masks_4d
    from lerobot.utils.constants import OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS

    model = policy.model
    lm = model.paligemma_with_expert.paligemma.model.language_model
    captured: list[torch.Tensor] = []
    hook = target_module(lm, layer).register_forward_pre_hook(lambda _m, args: captured.append(args[0]))
    attn = lm.config._attn_implementation
    try:
        images, img_masks = policy._preprocess_images(batch)
        prefix, pad, att = model.embed_prefix(
            images, img_masks, batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK]
        )
        att4d = prepare_attention_masks_4d(make_att_2d_masks(pad, att))
        # PyTorch's fused attention: the same values as pi0's eager prefix pass (tested), several times faster.
        lm.config._attn_implementation = "sdpa"
        model.paligemma_with_expert.forward(
            attention_mask=att4d,
            position_ids=torch.cumsum(pad, dim=1) - 1,
            past_key_values=None,
            inputs_embeds=[prefix, None],
            use_cache=False,
        )
    finally:
        hook.remove()
        lm.config._attn_implementation = attn
    if not captured:
        raise RuntimeError(f"the layer-{layer} hook did not fire in pi0's prefix pass")
    present = [k for k in policy.config.image_features if k in batch]
    h, w = policy.config.image_resolution
    n_tok = (h // 14) * (w // 14)  # SigLIP's patch 14
    hidden = captured[0][:, : len(present) * n_tok]
    return hidden.unflatten(1, (len(present), n_tok)), present


def collect(
    policy, pre, dataset, store, indices: np.ndarray, layer: int, frame_batch: int, progress=None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Object-token features and targets of frames `indices` (global): (`K D_S`, `K D_T`), float32 on CPU."""
    feats, targets = [], []
    for start in range(0, len(indices), frame_batch):
        idx = indices[start : start + frame_batch]
        batch = torch.utils.data.default_collate([dataset[int(i)] for i in idx])
        got = batch["index"].numpy()
        if not np.array_equal(got, idx):
            raise ProbeError(
                f"dataset rows {idx.tolist()} hold global indices {got.tolist()}: the store and the "
                "dataset disagree (use --dataset for the store's own dataset)"
            )
        image, present = layer_image_tokens(policy, pre(batch), layer)
        missing = [c for c in store.cameras if c not in present]
        if missing:
            raise ProbeError(f"store cameras {missing} are not image inputs of the policy ({present})")
        slots = [present.index(c) for c in store.cameras]
        mask, tokens = store.lookup(idx)
        mask_t = torch.from_numpy(mask).to(image.device)
        feats.append(image[:, slots][mask_t].float().cpu())
        targets.append(torch.from_numpy(tokens))
        if progress is not None:
            progress.advance(len(idx))
    if not feats:
        raise ProbeError("no frames to probe")
    return torch.cat(feats), torch.cat(targets)


def make_probe(d_in: int, hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, hidden), nn.GELU(), nn.Linear(hidden, d_out))


def fit_probe(
    train_x: torch.Tensor,
    train_y: torch.Tensor,
    held_x: torch.Tensor,
    held_y: torch.Tensor,
    *,
    hidden: int,
    steps: int,
    lr: float,
    token_batch: int,
    seed: int,
    device: str,
    curve_points: int = 20,
    feature_norm: str = "none",
) -> dict[str, Any]:
    """Train the 2-layer MLP probe on (`K D_S` features, `K D_T` targets); -> losses and a held-out curve."""
    if len(train_x) == 0 or len(held_x) == 0:
        raise ProbeError(
            f"{len(train_x)} train and {len(held_x)} held-out object tokens: both splits need frames "
            "with a target object"
        )
    if feature_norm == "channel":
        mu, sd = train_x.mean(0), train_x.std(0).clamp_min(1e-6)
        train_x, held_x = (train_x - mu) / sd, (held_x - mu) / sd
    elif feature_norm == "token":
        train_x = torch.nn.functional.layer_norm(train_x, train_x.shape[-1:])
        held_x = torch.nn.functional.layer_norm(held_x, held_x.shape[-1:])
    elif feature_norm != "none":
        raise ProbeError(f"feature_norm {feature_norm!r}: choose one of {FEATURE_NORMS}")
    tx, hx = train_x.to(device), held_x.to(device)
    ty, hy = train_y.to(device), held_y.to(device)
    torch.manual_seed(seed)
    probe = make_probe(tx.shape[1], hidden, ty.shape[1]).to(device)
    opt = torch.optim.AdamW(probe.parameters(), lr=lr, weight_decay=0.0)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=steps, eta_min=lr * 0.1)
    gen = torch.Generator(device="cpu").manual_seed(seed)

    def loss_of(x, y) -> float:
        with torch.no_grad():
            losses = [
                masked_normalized_mse(
                    probe(x[i : i + 65536])[None],
                    y[i : i + 65536][None],
                    torch.ones(1, len(x[i : i + 65536]), dtype=torch.bool, device=x.device),
                )
                * len(x[i : i + 65536])
                for i in range(0, len(x), 65536)
            ]
        return float(sum(losses) / len(x))

    every = max(1, steps // max(curve_points, 1))
    curve = []
    for step in range(1, steps + 1):
        pick = torch.randint(len(tx), (min(token_batch, len(tx)),), generator=gen).to(device)
        ones = torch.ones(1, len(pick), dtype=torch.bool, device=device)
        loss = masked_normalized_mse(probe(tx[pick])[None], ty[pick][None], ones)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if step % every == 0 or step == steps:
            curve.append({"step": step, "heldout_loss": loss_of(hx, hy)})
    return {"train_loss": loss_of(tx, ty), "heldout_loss": loss_of(hx, hy), "curve": curve}


def _frames_of(store, episodes: list[int], max_frames: int, rng: np.random.Generator) -> np.ndarray:
    idx = np.unique(np.concatenate([store.rows(e).column("index").to_numpy() for e in episodes]))
    if len(idx) > max_frames:
        idx = np.sort(rng.choice(idx, max_frames, replace=False))
    return idx


def run(cfg: ProbeConfig) -> dict[str, Any]:
    """Probe each policy on the same split and frames; writes probe.json, probe.md and probe.png under `cfg.out`."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from sam3d import console
    from sam3d.device import resolve_device
    from sam3d.train.eval.policy import load_policy
    from sam3d.train.store_checks import StoreMismatchError, dataset_root, open_store

    if not cfg.policies:
        raise ProbeError("give at least one --policy")
    if cfg.feature_norm not in FEATURE_NORMS:
        raise ProbeError(f"feature_norm {cfg.feature_norm!r}: choose one of {FEATURE_NORMS}")
    try:
        store = open_store(cfg.cache)
    except StoreMismatchError as e:
        raise ProbeError(str(e)) from e
    root = cfg.dataset or dataset_root(store.root, store.manifest)
    if not (Path(root) / "meta" / "info.json").is_file():
        raise ProbeError(
            f"{root}: not a LeRobot v3 dataset (the store's frames come from it; pass --dataset)"
        )
    dataset = LeRobotDataset(
        store.manifest.source.repo_id or "local/dataset", root=root, video_backend="pyav"
    )
    train_eps, held_eps = split_episodes(list(store.done), cfg.holdout, cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    train_idx = _frames_of(store, train_eps, cfg.max_frames, rng)
    held_idx = _frames_of(store, held_eps, cfg.max_frames, rng)
    device = resolve_device(cfg.device)

    loaded = []
    for name, path in cfg.policies:
        policy, pre, _ = load_policy(path, device)
        loaded.append((name, path, policy, pre))
    layer = cfg.layer
    if layer is None:
        layer = next(
            (int(p.config.align_layer) for _, _, p, _ in loaded if hasattr(p.config, "align_layer")), None
        )
        if layer is None:
            raise ProbeError("no policy is a pi0_align checkpoint to take align_layer from; pass --layer")

    rows = []
    for name, path, policy, pre in loaded:
        for p in policy.parameters():
            p.requires_grad_(False)
        policy.eval()
        n = len(train_idx) + len(held_idx)
        with console.progress(f"{name}: layer-{layer} features", total=n, unit="frame") as bar:
            tx, ty = collect(policy, pre, dataset, store, train_idx, layer, cfg.frame_batch, bar)
            hx, hy = collect(policy, pre, dataset, store, held_idx, layer, cfg.frame_batch, bar)
        fit = fit_probe(
            tx,
            ty,
            hx,
            hy,
            hidden=cfg.hidden,
            steps=cfg.steps,
            lr=cfg.lr,
            token_batch=cfg.token_batch,
            seed=cfg.seed,
            device=device,
            curve_points=cfg.curve_points,
            feature_norm=cfg.feature_norm,
        )
        rows.append(
            {
                "name": name,
                "policy": str(path),
                "type": policy.config.type,
                "layer": layer,
                "d_student": int(tx.shape[1]),
                "d_teacher": int(ty.shape[1]),
                "train_frames": len(train_idx),
                "heldout_frames": len(held_idx),
                "train_tokens": len(tx),
                "heldout_tokens": len(hx),
                **fit,
            }
        )
        del policy
    results = {
        "store": str(cfg.cache),
        "dataset": str(root),
        "layer": layer,
        "seed": cfg.seed,
        "holdout_episodes": held_eps,
        "train_episodes": train_eps,
        "probe": {
            "hidden": cfg.hidden,
            "steps": cfg.steps,
            "lr": cfg.lr,
            "token_batch": cfg.token_batch,
            "loss": "masked_normalized_mse(sum)",
            "feature_norm": cfg.feature_norm,
        },
        "policies": rows,
    }
    from sam3d.schemas.fileio import atomic_write

    cfg.out.mkdir(parents=True, exist_ok=True)
    atomic_write(cfg.out / "probe.json", json.dumps(results, indent=1) + "\n")
    atomic_write(cfg.out / "probe.md", probe_table(results))
    plot(results, cfg.out / "probe.png")
    return results


def probe_table(results: dict[str, Any]) -> str:
    lines = [
        f"# Probe loss at layer {results['layer']} (masked normalised MSE, per token 2(1-cos); lower = targets "
        "more recoverable)",
        "",
        "| Policy | type | held-out probe loss | probe train loss | held-out tokens | train tokens |",
        "|---|---|---|---|---|---|",
    ]
    for r in results["policies"]:
        lines.append(
            f"| {r['name']} | {r['type']} | {r['heldout_loss']:.4f} | {r['train_loss']:.4f} | "
            f"{r['heldout_tokens']} | {r['train_tokens']} |"
        )
    rows = results["policies"]
    if len(rows) >= 2:
        base = rows[0]
        for r in rows[1:]:
            rel = (
                (r["heldout_loss"] - base["heldout_loss"]) / base["heldout_loss"]
                if base["heldout_loss"]
                else math.nan
            )
            lines += ["", f"{r['name']} vs {base['name']}: held-out probe loss {100 * rel:+.1f} %."]
    lines += [
        "",
        f"Held-out episodes {results['holdout_episodes']}, seed {results['seed']}, 2-layer MLP hidden "
        f"{results['probe']['hidden']}, {results['probe']['steps']} steps.",
    ]
    return "\n".join(lines) + "\n"


def plot(results: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = results["policies"]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9, 3.6))
    ax1.bar(
        [r["name"] for r in rows],
        [r["heldout_loss"] for r in rows],
        color=[f"C{i}" for i in range(len(rows))],
    )
    ax1.set_ylabel("held-out probe loss")
    ax1.set_title(f"layer {results['layer']}")
    for i, r in enumerate(rows):
        ax2.plot(
            [c["step"] for c in r["curve"]],
            [c["heldout_loss"] for c in r["curve"]],
            label=r["name"],
            color=f"C{i}",
        )
    ax2.set_xlabel("probe step")
    ax2.set_ylabel("held-out loss")
    ax2.legend()
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
