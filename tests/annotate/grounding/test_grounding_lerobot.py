"""End to end with the tiny preset: frames read by the ingest source (lerobot's own reader and pyav
decoder) from the LeRobot fixture dataset and from the real SO-101 sample (AV1, 640x360), through
detection, SAM2 masks and token masks to rows of the store's frame table."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from grounding_helpers import assert_valid_rows, subtasks_for

from sam3d.annotate.grounding.step import GroundingConfig, GroundingStep, grounding_episode
from sam3d.annotate.ingest import open_source
from sam3d.schemas import codec
from sam3d.schemas.grid import token_mask

FORCED = GroundingConfig(box_threshold=0.0, text_threshold=0.0, redetect_every=10)


def test_fixture_dataset_end_to_end(detector, segmenter, lerobot_dataset_root, synthetic_episodes):
    source = open_source(lerobot_dataset_root)
    episodes = list(source.episodes())
    assert len(episodes) == len(synthetic_episodes)
    step = GroundingStep(detector, segmenter, FORCED)
    offset = 0
    for ep, truth in zip(episodes, synthetic_episodes, strict=True):
        if ep.episode_index in (0, 2):  # a one-subtask and a two-subtask instruction
            subtasks = subtasks_for(
                ep.episode_index,
                ep.length,
                truth.subtask_spans,
                [t for t, _ in truth.targets],
                ep.instruction,
            )
            episode = grounding_episode(ep, subtasks)
            assert episode.index_start == offset and episode.cameras == list(truth.frames)
            res = step.ground(episode)
            table = assert_valid_rows(res, episode)
            assert table.column("index").to_pylist()[0] == offset
            assert set(table.column("subtask_index").to_pylist()) == set(range(len(truth.targets)))
            for cam in episode.cameras:
                calls = res.calls.per_camera[cam]
                n_keyframes = sum(-(-(e - s + 1) // FORCED.redetect_every) for s, e in truth.subtask_spans)
                assert (
                    n_keyframes
                    <= calls["detector"]
                    <= n_keyframes + FORCED.loss_redetect_budget * len(truth.targets)
                )
            # Token masks are the rule applied to the stored mask, on the frame's own size.
            for r in res.results[:: max(1, len(res.results) // 12)]:
                if r.has_target:
                    assert np.array_equal(r.token_mask, token_mask(r.mask(), FORCED.grid, FORCED.token_mask))
        offset += ep.length


def test_real_so101_sample_end_to_end(detector, segmenter, shared_samples):
    """The real dataset: one AV1 wrist camera at 640x360 (letterboxed by pi0), episode 4 (90 frames,
    global indices from 1530), split into two subtasks; once with hits forced and once with none."""
    source = open_source(shared_samples / "lerobot" / "so101_wrist_v30")
    ep = next(e for e in source.episodes() if e.episode_index == 4)
    assert ep.length == 90 and ep.camera_keys == ("observation.images.wrist",)
    subtasks = subtasks_for(4, 90, [(0, 44), (45, 89)], ["object", "object"], ep.instruction)
    episode = grounding_episode(ep, subtasks)
    assert episode.index_start == 1530
    frame = episode.frames["observation.images.wrist"][0:1]
    assert frame.shape == (1, 360, 640, 3) and frame.dtype == np.uint8

    res = GroundingStep(detector, segmenter, replace(FORCED, redetect_every=15)).ground(episode)
    table = assert_valid_rows(res, episode)
    assert table.column("index").to_pylist() == list(range(1530, 1620))
    calls = res.calls.per_camera["observation.images.wrist"]
    assert 6 <= calls["detector"] <= 8 and calls["segmenter_video"] >= 90
    with_target = [r for r in res.results if r.has_target]
    assert with_target, "forced detections must give masks"
    for r in with_target[::10]:
        mask = codec.rle_decode(r.mask_rle, (360, 640))
        bits = codec.bitmap_unpack(r.to_row()["token_mask"], 256).reshape(16, 16)
        # Letterbox: 126 image rows centred in 224, so grid rows 0-2 and 13-15 are padding.
        assert not bits[:3].any() and not bits[13:].any()
        assert np.array_equal(bits.ravel(), token_mask(mask, FORCED.grid, FORCED.token_mask))

    none = GroundingStep(detector, segmenter, replace(FORCED, box_threshold=1.0, redetect_every=15)).ground(
        episode
    )
    assert_valid_rows(none, episode)
    assert none.frames_without_target() == 90 and none.calls.detector == 6 and none.calls.segmenter_video == 0
