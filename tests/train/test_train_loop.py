"""The training loop on the sample store with the tiny preset: learning, outputs, checkpoints, resume."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
import torch

from sam3d.train.checkpoint import RunDirError
from sam3d.train.loop import openpi_schedule
from sam3d.train.metrics import read_metrics
from sam3d.train.run_setup import SetupError


def test_align_loss_falls_and_every_output_is_written(aligned_run):
    rows = read_metrics(aligned_run)
    assert [r["step"] for r in rows] == list(range(1, 51))
    for r in rows:
        assert {"flow_loss", "align_loss", "loss", "grad_norm", "lr", "samples_per_s"} <= r.keys()
        assert all(math.isfinite(v) for v in r.values())
    # Logged per batch, the alignment loss is noisy (a batch with no object token logs 0): compare
    # the means of the first and last ten batches that had targets.
    align = [r["align_loss"] for r in rows if r["align_loss"] > 0]
    first, last = sum(align[:10]) / 10, sum(align[-10:]) / 10
    assert last < 0.7 * first, f"align loss did not fall: first 10 steps {first:.3f}, last 10 {last:.3f}"
    # The loss is composed as documented: L = L_action + alpha * L_align (alpha 0.25).
    for r in rows:
        assert r["loss"] == pytest.approx(r["flow_loss"] + 0.25 * r["align_loss"], rel=1e-5)

    assert (aligned_run / "loss_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert list((aligned_run / "tb").glob("events.out.tfevents.*"))
    resolved = json.loads((aligned_run / "train_config.json").read_text())
    assert resolved["preset"] == "tiny" and resolved["steps"] == 50 and resolved["world_size"] == 1
    assert resolved["store"]["teacher_dim"] == 64 and resolved["policy"]["align_layer"] == 3

    ckpt = (aligned_run / "checkpoints" / "last").resolve()
    assert ckpt.name == "000050"
    config = json.loads((ckpt / "pretrained_model" / "config.json").read_text())
    assert config["type"] == "pi0_align" and config["align_cameras"] == [
        "observation.images.front",
        "observation.images.wrist",
    ]
    for f in ("model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"):
        assert (ckpt / "pretrained_model" / f).is_file(), f
    for f in (
        "optimizer_state.safetensors",
        "scheduler_state.json",
        "rng_state.safetensors",
        "data_state.json",
    ):
        assert (ckpt / "training_state" / f).is_file(), f
    data = json.loads((ckpt / "training_state" / "data_state.json").read_text())
    # 120 frames / batch 4 = 30 batches per epoch: 50 steps end in epoch 1, 20 batches in.
    assert data == {
        "step": 50,
        "micro_batches": 50,
        "epoch": 1,
        "batch_in_epoch": 20,
        "world_size": 1,
        "batch_size_per_process": 4,
    }
    assert resolved["batch_size"] == 4 and resolved["batch_size_per_process"] == 4
    assert resolved["store"]["episodes"] == [0, 1, 2, 3] and resolved["store"]["episodes_left_out"] == []
    assert not list((aligned_run / "checkpoints").glob("*.tmp"))


def test_trained_policy_has_a_lower_align_loss_than_an_untrained_one(aligned_run, sample_store):
    """Noise-free: the same eval batches and the same flow noise through the untrained and the trained policy."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from sam3d.schemas.store import StoreReader
    from sam3d.train.join import TargetJoin
    from sam3d.train.policy.modeling_pi0_align import PI0AlignPolicy
    from sam3d.train.policy.processor_pi0_align import make_pi0_align_pre_post_processors
    from sam3d.train.store_checks import dataset_root

    trained = PI0AlignPolicy.from_pretrained(
        aligned_run / "checkpoints" / "last" / "pretrained_model"
    ).train()
    torch.manual_seed(42)
    untrained = PI0AlignPolicy(trained.config).train()
    store = StoreReader(sample_store)
    ds = LeRobotDataset(
        "eval",
        root=dataset_root(store.root, store.manifest),
        video_backend="pyav",
        delta_timestamps={"action": [i / 10 for i in trained.config.action_delta_indices]},
    )
    pre, _ = make_pi0_align_pre_post_processors(trained.config, ds.meta.stats)
    join = TargetJoin(store)
    losses = {"trained": 0.0, "untrained": 0.0}
    with torch.no_grad():
        for start in (0, 37, 64, 101):  # four batches of 4 frames across the episodes
            batch = pre(join([ds[i] for i in range(start, start + 4)]))
            for name, policy in (("trained", trained), ("untrained", untrained)):
                torch.manual_seed(0)
                losses[name] += float(policy.compute_losses(batch)[1])
    assert losses["trained"] < 0.5 * losses["untrained"], losses


def test_learning_rate_follows_openpis_schedule(aligned_run, tiny_cfg):
    from sam3d.train.presets import preset

    cfg = preset("tiny")
    f = openpi_schedule(cfg)
    rows = read_metrics(aligned_run)
    for r in rows:
        assert r["lr"] == pytest.approx(cfg.lr * f(r["step"] - 1), rel=1e-9)
    assert f(0) == pytest.approx(1 / (cfg.warmup_steps + 1))  # openpi/optax: warmup starts at peak/(w+1)
    assert f(cfg.warmup_steps) == pytest.approx(1.0)
    assert f(cfg.decay_steps) == pytest.approx(cfg.lr_end / cfg.lr) and f(10 * cfg.decay_steps) == f(
        cfg.decay_steps
    )
    pi0 = preset("pi0_libero")
    g = openpi_schedule(pi0)
    assert pi0.lr == 2.5e-5 and pi0.warmup_steps == 1000 and pi0.betas == (0.9, 0.95) and pi0.clip_norm == 1.0
    assert pi0.lr * g(1000) == pytest.approx(2.5e-5) and pi0.lr * g(30_000) == pytest.approx(2.5e-6)


@pytest.fixture(scope="module")
def resume_runs(tmp_path_factory, sample_store, tiny_cfg):
    """4 steps straight, and 2 steps then `resume` to 4; batch 1 x 2 accumulated micro-batches."""
    from sam3d.train.loop import run

    base = tmp_path_factory.mktemp("resume")
    kw = dict(batch_size=1, grad_accum=2)
    straight = run(tiny_cfg(sample_store, base / "straight", steps=4, **kw))
    half = run(tiny_cfg(sample_store, base / "resumed", steps=2, **kw))
    half_metrics = read_metrics(half)
    resumed = run(tiny_cfg(sample_store, base / "resumed", steps=4, resume=True, **kw))
    return straight, resumed, half_metrics


def test_resume_gives_the_same_losses_as_a_straight_run(resume_runs):
    from safetensors.torch import load_file

    straight, resumed, half_metrics = resume_runs
    a, b = read_metrics(straight), read_metrics(resumed)
    assert [r["step"] for r in b] == [1, 2, 3, 4] and half_metrics == b[:2]
    for ra, rb in zip(a, b, strict=True):
        for k in ("flow_loss", "align_loss", "grad_norm", "lr"):
            assert ra[k] == rb[k], f"step {ra['step']} {k}: straight {ra[k]} vs resumed {rb[k]}"
    wa = load_file(str(straight / "checkpoints" / "last" / "pretrained_model" / "model.safetensors"))
    wb = load_file(str(resumed / "checkpoints" / "last" / "pretrained_model" / "model.safetensors"))
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    data = json.loads((resumed / "checkpoints" / "last" / "training_state" / "data_state.json").read_text())
    assert data["micro_batches"] == 8  # 4 steps x 2 accumulated micro-batches
    assert sorted(p.name for p in (resumed / "checkpoints").iterdir()) == ["000002", "000004", "last"]


def test_run_folder_rules(resume_runs, sample_store, tiny_cfg, tmp_path):
    from sam3d.train.loop import run

    straight, _, _ = resume_runs
    with pytest.raises(RunDirError, match="already holds a training run"):
        run(tiny_cfg(sample_store, straight, steps=6, batch_size=1, grad_accum=2))
    with pytest.raises(RunDirError, match=r"other settings \(batch_size, grad_accum differ\)"):
        run(tiny_cfg(sample_store, straight, steps=6, resume=True))
    with pytest.raises(RunDirError, match="no checkpoint to resume"):
        run(tiny_cfg(sample_store, tmp_path / "empty", steps=2, resume=True))
    # FSDP where it cannot run (one process, no CUDA): refused, not a silent fall-back to plain training.
    with pytest.raises(SetupError, match="--fsdp needs CUDA processes"):
        run(tiny_cfg(sample_store, tmp_path / "fsdp", steps=1, fsdp=True))
    assert not (tmp_path / "fsdp").exists()
    # A tokenizer that can't be had offline (the gated PaliGemma one): a clear error before any model is built.
    cfg = tiny_cfg(sample_store, tmp_path / "tok", steps=1)
    cfg = dataclasses.replace(
        cfg, policy=dataclasses.replace(cfg.policy, tokenizer_name="google/paligemma-3b-pt-224")
    )
    with pytest.raises(SetupError, match="tokenizer 'google/paligemma-3b-pt-224' cannot be loaded"):
        run(cfg)
    assert not (tmp_path / "tok" / "checkpoints").exists()


def test_bf16_gradient_checkpointing_and_ema(tmp_path, sample_store, tiny_cfg):
    from safetensors.torch import load_file

    from sam3d.train.loop import run

    out = run(
        tiny_cfg(
            sample_store, tmp_path / "bf16", steps=2, bf16=True, gradient_checkpointing=True, ema_decay=0.5
        )
    )
    rows = read_metrics(out)
    assert len(rows) == 2 and all(math.isfinite(r["align_loss"]) and r["align_loss"] > 0 for r in rows)
    ckpt = out / "checkpoints" / "last"
    config = json.loads((ckpt / "pretrained_model" / "config.json").read_text())
    assert config["gradient_checkpointing"] is True
    ema = load_file(str(ckpt / "training_state" / "ema.safetensors"))
    raw = load_file(str(ckpt / "pretrained_model" / "model.safetensors"))
    assert ema.keys() <= raw.keys() and any("align_projector" in k for k in ema)
    # EMA (decay 0.5, two updates) is not the last weights: it keeps part of the earlier ones.
    k = "align_projector.3.weight"
    assert not torch.equal(ema[k], raw[k])

    # `sam3d export` takes the EMA weights by default when the run kept them (as openpi evaluates EMA).
    from sam3d.train.export import ExportConfig
    from sam3d.train.export import run as export

    plain = load_file(
        str(export(ExportConfig(checkpoint=str(out), out=str(tmp_path / "exp"))) / "model.safetensors")
    )
    name = next(k for k in ema if not k.startswith("align_projector"))
    assert torch.equal(plain[name], ema[name].to(plain[name].dtype)) and not torch.equal(
        plain[name], raw[name]
    )
