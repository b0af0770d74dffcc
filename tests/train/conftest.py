"""Fixtures of the training tests: tiny `pi0_align` configs and batches, and shared training runs on the
session's sample store (so the 50-step run, its checkpoint and its export are made once)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

FRONT, WRIST = "observation.images.front", "observation.images.wrist"


@pytest.fixture(scope="module", autouse=True)
def one_intra_op_thread():
    """Tiny models on a shared 2-core machine: one intra-op thread costs about a third of the CPU time of two
    (OpenMP workers spin between the many small ops) and is faster in wall time too. Restored after each
    module: under `pytest -n 2` a worker runs other areas' tests after these, and a store annotated on one
    thread need not match, byte for byte, one annotated on two (the kill/resume test compares them)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def make_align_config():
    """`make_align_config(**overrides)` -> a tiny PI0AlignConfig with the sample dataset's features (short
    sequences: unit tests of the policy need no 224 px grid)."""
    from lerobot.configs import FeatureType, PolicyFeature

    from sam3d.train.policy.configuration_pi0_align import PI0AlignConfig
    from sam3d.train.tiny import TinyPi0Spec

    def make(**kw):
        base = dict(
            device="cpu",
            tiny=TinyPi0Spec(),
            chunk_size=4,
            n_action_steps=4,
            max_state_dim=8,
            max_action_dim=8,
            align_layer=2,
            teacher_dim=16,
            projector_hidden_dim=32,
            align_cameras=[FRONT, WRIST],
            # 56 px -> 4x4 tokens per camera and 8 language tokens: the same code paths, a short sequence.
            image_resolution=(56, 56),
            tokenizer_max_length=8,
        )
        cfg = PI0AlignConfig(**(base | kw))
        cfg.input_features = {
            FRONT: PolicyFeature(FeatureType.VISUAL, (3, 96, 128)),
            WRIST: PolicyFeature(FeatureType.VISUAL, (3, 96, 96)),
            "observation.state": PolicyFeature(FeatureType.STATE, (4,)),
        }
        cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (4,))}
        return cfg

    return make


@pytest.fixture(scope="session")
def make_batch():
    """`make_batch(config, B, seed, targets=True)` -> a model-ready batch (already 'preprocessed'): random
    images in [0, 1], language tokens, state, actions and, with `targets`, a random object mask (some frames
    empty) with unit teacher tokens."""
    import torch

    from sam3d.train.policy.modeling_pi0_align import ALIGN_MASK, ALIGN_TOKENS

    def make(cfg, b=2, seed=0, targets=True):
        g = torch.Generator().manual_seed(seed)
        n_tok = cfg.tokens_per_camera
        batch = {
            FRONT: torch.rand(b, 3, 96, 128, generator=g),
            WRIST: torch.rand(b, 3, 96, 96, generator=g),
            "observation.state": torch.randn(b, 4, generator=g),
            "action": torch.randn(b, cfg.chunk_size, 4, generator=g),
            "observation.language.tokens": torch.randint(4, 100, (b, cfg.tokenizer_max_length), generator=g),
            "observation.language.attention_mask": torch.ones(b, cfg.tokenizer_max_length, dtype=torch.bool),
        }
        if targets:
            mask = torch.rand(b, len(cfg.aligned_cameras), n_tok, generator=g) < 0.2
            mask[-1] = False  # a frame whose target was not found
            tok = torch.randn(int(mask.sum()), cfg.teacher_dim, generator=g)
            batch[ALIGN_MASK], batch[ALIGN_TOKENS] = mask, torch.nn.functional.normalize(tok, dim=-1)
        return batch

    return make


@pytest.fixture(scope="session")
def tiny_cfg():
    """`tiny_cfg(store, out, **overrides)` -> the `tiny` preset's TrainConfig, with batch 2 for speed."""
    from sam3d.train.presets import preset

    def make(store: Path, out: Path, **kw):
        kw.setdefault("batch_size", 2)
        return dataclasses.replace(preset("tiny"), cache=str(store), out=str(out), **kw)

    return make


@pytest.fixture(scope="session")
def aligned_run(tmp_path_factory, sample_store, tiny_cfg) -> Path:
    """50 steps of the tiny preset as it is (batch 4) on the sample store (read-only for tests)."""
    from sam3d.train.loop import run

    return run(tiny_cfg(sample_store, tmp_path_factory.mktemp("runs") / "aligned", steps=50, batch_size=4))
