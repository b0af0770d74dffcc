"""The dataset/store join, the pre-step-1 store checks, and the resumable data order."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from sam3d.schemas.store import StoreReader
from sam3d.train.join import TargetJoin
from sam3d.train.policy.modeling_pi0_align import ALIGN_MASK, ALIGN_TOKENS
from sam3d.train.sampling import EpochSampler, SeededItems
from sam3d.train.store_checks import StoreMismatchError, check_store, open_dataset_meta


@pytest.fixture(scope="module")
def dataset(lerobot_dataset_root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("sam3d/synthetic", root=lerobot_dataset_root, video_backend="pyav")


def test_join_attaches_each_frames_targets_through_the_preprocessor(sample_store, dataset, make_align_config):
    from sam3d.train.policy.processor_pi0_align import make_pi0_align_pre_post_processors
    from sam3d.train.tiny import make_tiny_tokenizer

    store = StoreReader(sample_store)
    picks = [0, 6, 45, 119]  # frame 6 is a 'target not found' frame (every 7th)
    batch = TargetJoin(store)([dataset[i] for i in picks])
    mask, tokens = store.lookup(picks)
    assert batch[ALIGN_MASK].shape == (4, 2, 256) and batch[ALIGN_MASK].dtype == torch.bool
    np.testing.assert_array_equal(batch[ALIGN_MASK].numpy(), mask)
    np.testing.assert_array_equal(batch[ALIGN_TOKENS].numpy(), tokens)
    assert not batch[ALIGN_MASK][1].any() and batch[ALIGN_MASK][0].any()
    assert batch[ALIGN_TOKENS].shape == (int(mask.sum()), 64)

    # lerobot's pi0 preprocessor keeps the `observation.align.*` keys as they are (no batching, no normalising).
    tok_dir = sample_store.parent / "tok"
    make_tiny_tokenizer(["put the red cube in the blue bowl"]).save_pretrained(tok_dir)
    cfg = make_align_config(tokenizer_name=str(tok_dir), image_resolution=(224, 224), teacher_dim=64)
    pre, _ = make_pi0_align_pre_post_processors(cfg, dataset.meta.stats)
    out = pre(batch)
    assert torch.equal(out[ALIGN_MASK], batch[ALIGN_MASK]) and torch.equal(
        out[ALIGN_TOKENS], batch[ALIGN_TOKENS]
    )
    assert out["observation.language.tokens"].shape == (4, cfg.tokenizer_max_length)


def test_frames_without_store_rows_get_an_empty_mask(
    tmp_path, lerobot_dataset_root, synthetic_episodes, dataset
):
    from fixtures.store import write_sample_store

    part = tmp_path / "part"
    write_sample_store(
        part, lerobot_dataset_root, synthetic_episodes[:1], dim=64
    )  # episode 0 only (frames 0-29)
    store = StoreReader(part)
    batch = TargetJoin(store)([dataset[i] for i in (3, 40)])
    assert batch[ALIGN_MASK][0].any() and not batch[ALIGN_MASK][1].any()
    assert batch[ALIGN_TOKENS].shape[0] == int(store.lookup([3])[0].sum())


def _store_with(tmp_path, lerobot_dataset_root, episodes, **kw):
    from fixtures.store import write_sample_store

    root = tmp_path / "store"
    write_sample_store(root, lerobot_dataset_root, episodes, **kw)
    return root


@pytest.mark.parametrize(
    "case, expect",
    [
        ("teacher_dim", "teacher dimension: store D_T 32"),
        ("grid", "student grid: store input size 112 px"),
        ("cameras", "store cameras ['observation.images.top'] are not in the dataset"),
        ("format_version", "format version: store format version 2.0 cannot be read"),
    ],
)
def test_mismatching_store_is_refused_before_training(
    case, expect, tmp_path, lerobot_dataset_root, synthetic_episodes, tiny_cfg
):
    from sam3d.demo.sample import make_episode
    from sam3d.schemas.manifest import StudentGrid
    from sam3d.train.loop import run

    eps = synthetic_episodes[:1]
    if case == "teacher_dim":
        root = _store_with(tmp_path, lerobot_dataset_root, eps, dim=32)
    elif case == "grid":
        root = _store_with(
            tmp_path, lerobot_dataset_root, eps, dim=64, grid=StudentGrid(input_size=112, grid_h=8, grid_w=8)
        )
    elif case == "cameras":  # annotated from a recording whose front camera was called 'top'
        cams = {"observation.images.top": (96, 128), "observation.images.wrist": (96, 96)}
        root = _store_with(
            tmp_path, lerobot_dataset_root, [make_episode(seed=0, n_frames=30, cameras=cams)], dim=64
        )
    else:
        root = _store_with(tmp_path, lerobot_dataset_root, eps, dim=64)
        manifest = json.loads((root / "manifest.json").read_text())
        (root / "manifest.json").write_text(json.dumps(manifest | {"format_version": "2.0"}))
    out = tmp_path / "run"
    with pytest.raises(StoreMismatchError, match=expect.replace("[", r"\[").replace("]", r"\]")):
        run(tiny_cfg(root, out, steps=1))
    assert not out.exists()  # refused before anything was written


def test_camera_order_of_a_resumed_policy_must_match(
    tmp_path, lerobot_dataset_root, synthetic_episodes, make_align_config
):
    """A policy trained on [front, wrist] (e.g. a checkpoint being resumed) meets a store in [wrist, front] order."""
    wrist, front = "observation.images.wrist", "observation.images.front"
    root = _store_with(tmp_path, lerobot_dataset_root, synthetic_episodes[:1], dim=64, cameras=[wrist, front])
    store = StoreReader(root)
    cfg = make_align_config(image_resolution=(224, 224), teacher_dim=64)  # aligns [front, wrist]
    with pytest.raises(StoreMismatchError) as err:
        check_store(store.manifest, cfg, open_dataset_meta(store), store)
    assert f"cameras: store ['{wrist}', '{front}'], policy aligns ['{front}', '{wrist}']" in str(err.value)
    assert "store order" in str(err.value)
    # The same config fits a store in its own order.
    check_store(
        StoreReader(
            _store_with(tmp_path / "ok", lerobot_dataset_root, synthetic_episodes[:1], dim=64)
        ).manifest,
        cfg,
        open_dataset_meta(store),
    )


def test_epoch_sampler_resumes_mid_epoch_and_shards_ranks():
    s = EpochSampler(10, seed=3)
    full = list(s)
    assert sorted(k % 10 for k in full) == list(range(10)) and full != sorted(full)
    s.set_position(0, 4)
    assert list(s) == full[4:]
    s.set_position(1, 0)
    second = list(s)
    assert all(k // 10 == 1 for k in second) and [k % 10 for k in second] != [k % 10 for k in full]
    ranks = [list(EpochSampler(10, seed=3, rank=r, world=2)) for r in (0, 1)]
    assert sorted(ranks[0] + ranks[1]) == sorted(full) and not set(ranks[0]) & set(ranks[1])


def test_seeded_items_make_augmentation_a_function_of_epoch_and_sample(dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from sam3d.train.sampling import color_jitter

    jittered = LeRobotDataset(
        "sam3d/synthetic", root=dataset.root, video_backend="pyav", image_transforms=color_jitter()
    )
    items = SeededItems(jittered, seed=7)
    n = len(items)
    torch.manual_seed(0)
    before = torch.random.get_rng_state()
    a, b, c = items[5], items[5], items[n + 5]  # sample 5 of epoch 0 twice, then of epoch 1
    assert torch.equal(torch.random.get_rng_state(), before)  # the global RNG (pi0's noise) is untouched
    key = "observation.images.front"
    assert torch.equal(a[key], b[key]) and not torch.equal(a[key], c[key])
    assert not torch.equal(a[key], dataset[5][key])  # jitter did change the pixels


def test_store_of_another_dataset_is_refused(tmp_path, lerobot_dataset_root, make_align_config):
    from sam3d.demo.sample import make_episode

    # An episode of 20 frames annotated as episode 0, whose dataset episode has 30.
    root = _store_with(tmp_path, lerobot_dataset_root, [make_episode(seed=0, n_frames=20)], dim=64)
    store = StoreReader(root)
    cfg = make_align_config(image_resolution=(224, 224), teacher_dim=64)
    with pytest.raises(StoreMismatchError, match="episode 0 has 20 frames in the store, 30 in the dataset"):
        check_store(store.manifest, cfg, open_dataset_meta(store), store)
