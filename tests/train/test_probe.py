"""The frozen-representation probe: features, split, fitting, outputs, CLI errors; and the paper's direction
(aligned < baseline) on a fixture store, in the slow tier."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from sam3d.train.probe import (
    ProbeConfig,
    ProbeError,
    fit_probe,
    layer_image_tokens,
    split_episodes,
    target_module,
)


def _probe_store(root: Path, n_episodes: int, n_frames: int) -> Path:
    """Episodes alternating between two single-step tasks (so held-out episodes show objects the probe has
    seen), images stored as PNG frames (fast to read); the sample store's colour-teacher targets."""
    from fixtures.store import write_sample_store
    from sam3d.demo.sample import make_episode, write_lerobot_dataset

    eps = [make_episode(seed=i, n_frames=n_frames, task=i % 2) for i in range(n_episodes)]
    write_lerobot_dataset(root / "ds", eps, use_videos=False)
    write_sample_store(root / "store", root / "ds", eps, dim=64)
    return root / "store"


def _train(store: Path, out: Path, steps: int, alpha: float | None = None, seed: int = 42) -> Path:
    from sam3d.train.loop import run
    from sam3d.train.presets import preset

    cfg = preset("tiny", cache=str(store), out=str(out), steps=steps, seed=seed)
    if alpha is not None:
        cfg = dataclasses.replace(cfg, policy=dataclasses.replace(cfg.policy, align_alpha=alpha))
    return run(cfg)


@pytest.fixture(scope="module")
def probe_case(tmp_path_factory):
    root = tmp_path_factory.mktemp("probe")
    store = _probe_store(root, n_episodes=4, n_frames=10)
    return store, _train(store, root / "run", steps=2, seed=0)


def test_split_is_by_episode_disjoint_and_seeded():
    tr, he = split_episodes(list(range(8)), 0.25, seed=3)
    assert len(he) == 2 and sorted(tr + he) == list(range(8)) and not set(tr) & set(he)
    assert split_episodes(list(range(8)), 0.25, seed=3) == (tr, he)
    assert split_episodes([4, 9], 0.9, seed=0)[0]  # always one episode left to train on
    with pytest.raises(ProbeError, match="needs >= 2"):
        split_episodes([0], 0.25, seed=0)


def test_probe_features_are_the_tokens_the_training_pass_aligns(probe_case):
    """The prefix-only pass the probe uses gives the same layer-m image tokens as pi0's joint training forward,
    where `PI0AlignPolicy` computes its alignment loss."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.pi0.modeling_pi0 import PI0Policy

    from sam3d.train.eval.policy import load_policy

    store, run_dir = probe_case
    policy, pre, _ = load_policy(run_dir, "cpu")
    ds = LeRobotDataset("x", root=store.parent / "ds", video_backend="pyav")
    batch = pre(torch.utils.data.default_collate([ds[i] for i in (0, 5, 13)]))
    image, present = layer_image_tokens(policy, batch, policy.config.align_layer)
    assert present == list(policy.config.image_features)
    assert image.shape == (3, 2, 256, policy.config.tiny.width)

    lm = policy.model.paligemma_with_expert.paligemma.model.language_model
    seen = []
    hook = target_module(lm, policy.config.align_layer).register_forward_pre_hook(
        lambda m, a: seen.append(a[0])
    )
    chunk = policy.config.chunk_size
    batch["action"] = batch["action"][:, None].expand(-1, chunk, -1)  # the prefix does not see the actions
    with torch.no_grad():  # pi0's own training forward (this batch carries no alignment targets)
        PI0Policy.forward(policy, batch)
    hook.remove()
    joint = seen[0][:, : 2 * 256].unflatten(1, (2, 256))
    torch.testing.assert_close(image, joint, atol=2e-5, rtol=1e-4)


def test_probe_run_writes_outputs_and_learns_more_than_a_constant(probe_case, tmp_path):
    """Two names for one checkpoint give identical results (deterministic); the probe's held-out loss beats the
    best constant direction (the mean train target), so it read something from the features."""
    from sam3d.train.probe import run

    store, run_dir = probe_case
    out = tmp_path / "probe"
    cfg = ProbeConfig(
        policies=(("a", run_dir), ("b", run_dir)),
        cache=store,
        out=out,
        steps=150,
        hidden=128,
        holdout=0.25,
        seed=1,
        device="cpu",
    )
    res = run(cfg)
    a, b = res["policies"]
    assert a["heldout_loss"] == b["heldout_loss"] and a["train_loss"] == b["train_loss"]
    assert a["layer"] == 3 and a["d_student"] == 64 and a["d_teacher"] == 64
    assert json.loads((out / "probe.json").read_text()) == res
    table = (out / "probe.md").read_text()
    assert (
        f"| a | pi0_align | {a['heldout_loss']:.4f} |" in table
        and "b vs a: held-out probe loss +0.0 %" in table
    )
    assert (out / "probe.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert set(res["holdout_episodes"]).isdisjoint(res["train_episodes"])

    # The constant baseline on the same held-out tokens.
    from sam3d.schemas.store import StoreReader

    reader = StoreReader(store)
    held = np.concatenate([reader.rows(e).column("index").to_numpy() for e in res["holdout_episodes"]])
    train = np.concatenate([reader.rows(e).column("index").to_numpy() for e in res["train_episodes"]])
    mean = torch.nn.functional.normalize(torch.from_numpy(reader.lookup(np.unique(train))[1]).mean(0), dim=0)
    held_tok = torch.nn.functional.normalize(torch.from_numpy(reader.lookup(np.unique(held))[1]), dim=-1)
    constant = float((held_tok - mean).pow(2).sum(-1).mean())
    assert a["heldout_loss"] < 0.8 * constant, (a["heldout_loss"], constant)


def test_fit_probe_refuses_empty_splits_and_unknown_norm():
    x, y = torch.randn(10, 8), torch.randn(10, 4)
    with pytest.raises(ProbeError, match="held-out object tokens"):
        fit_probe(x, y, x[:0], y[:0], hidden=4, steps=1, lr=1e-3, token_batch=4, seed=0, device="cpu")
    with pytest.raises(ProbeError, match="feature_norm"):
        fit_probe(
            x, y, x, y, hidden=4, steps=1, lr=1e-3, token_batch=4, seed=0, device="cpu", feature_norm="bn"
        )


def test_cli_errors_name_the_problem(tmp_path, probe_case):
    from sam3d.cli import app

    store, run_dir = probe_case
    r = CliRunner().invoke(app, ["probe", "--policy", str(run_dir), "--cache", str(tmp_path / "nostore")])
    assert r.exit_code == 2 and "nostore" in r.output and "no such feature store" in r.output
    r = CliRunner().invoke(
        app, ["probe", "--policy", f"x={run_dir}", "--policy", f"x={run_dir}", "--cache", str(store)]
    )
    assert r.exit_code == 2 and "names must differ" in r.output
    r = CliRunner().invoke(
        app, ["probe", "--policy", str(tmp_path), "--cache", str(store), "--out", str(tmp_path / "o")]
    )
    assert r.exit_code == 2 and "not a policy checkpoint" in r.output and not (tmp_path / "o").exists()


# In the default tier on purpose (about 100 s): the paper's claim, in miniature, is the point of the probe.
def test_aligned_policy_has_lower_probe_loss_than_the_same_policy_trained_without(tmp_path):
    """The paper's probe direction on a fixture store, tiny models: the tiny preset trained 30 steps (seed 42,
    batch 4) with the alignment loss (alpha 0.25) and without it (alpha 0), otherwise identical; the probe
    (300 steps, hidden 256) on held-out episodes for split/probe seeds 0, 1, 2. Measured here: baseline
    0.084 / 0.070 / 0.042, aligned 0.071 / 0.056 / 0.033."""
    from sam3d.train.probe import run

    store = _probe_store(tmp_path, n_episodes=8, n_frames=20)
    aligned = _train(store, tmp_path / "aligned", steps=30, seed=42)
    baseline = _train(store, tmp_path / "baseline", steps=30, alpha=0.0, seed=42)
    for seed in (0, 1, 2):
        res = run(
            ProbeConfig(
                policies=(("baseline", baseline), ("aligned", aligned)),
                cache=store,
                out=tmp_path / f"probe{seed}",
                steps=300,
                hidden=256,
                seed=seed,
                device="cpu",
            )
        )
        base, ours = (r["heldout_loss"] for r in res["policies"])
        assert ours < base, (seed, base, ours)
