"""The grounding step with the tiny preset (real Grounding DINO / SAM2.1 classes, random weights).

Random weights find nothing meaningful, so behaviour is made deterministic through the thresholds:
`box_threshold=0` keeps every query (a detection on every frame asked), `box_threshold=1` none; a
`lost_score` above the tiny tracker's object-score logit (about +1, see `tiny._tiny_segmenter`) makes
every tracked frame lost. Model calls are counted twice: by the step and by forward hooks on the models.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from grounding_helpers import assert_valid_rows, subtasks_for

from sam3d.annotate.grounding.instances import rank_instances
from sam3d.annotate.grounding.step import GroundingConfig, GroundingEpisode, GroundingStep
from sam3d.demo.sample import make_episode
from sam3d.schemas.manifest import TokenMaskRule

FRONT = "observation.images.front"
FORCED = GroundingConfig(box_threshold=0.0, text_threshold=0.0, redetect_every=25)


class ForwardCounter:
    """Counts a torch module's forward calls and the batch sizes they carried."""

    def __init__(self, module, batch_of=lambda args, kwargs: len(kwargs["pixel_values"])):
        self.calls, self.frames = 0, 0
        self._batch_of = batch_of
        self.handle = module.register_forward_pre_hook(self._hook, with_kwargs=True)

    def _hook(self, module, args, kwargs):
        self.calls += 1
        self.frames += self._batch_of(args, kwargs)

    def close(self):
        self.handle.remove()


@pytest.fixture(scope="module")
def long_episode():
    """100 frames, one subtask ("put the red cube in the blue bowl"), a 96x128 and a 96x96 camera."""
    ep = make_episode(seed=0, n_frames=100, task=0)
    subtasks = subtasks_for(0, ep.length, [(0, 99)], ["red cube"], ep.instruction)
    return GroundingEpisode(0, subtasks, ep.frames, list(ep.frames), index_start=1000)


def _counted_run(step, episode):
    det = ForwardCounter(step.detector.model)
    img = ForwardCounter(step.segmenter.image_model)
    try:
        return step.ground(episode), det, img
    finally:
        det.close()
        img.close()


def test_100_frames_K25_at_most_5_detector_calls_per_camera(detector, segmenter, long_episode):
    """Acceptance: K=25 on a 100-frame single-subtask episode runs the detector at most 5 times per
    camera, and every frame gets a mask or an explicit no-target record, whether the track holds
    (default `lost_score`) or is lost on every frame (then one loss-triggered re-detection is allowed)."""
    # Both cameras with the track holding; the front camera alone with it lost everywhere (CPU time).
    for cfg, expect_det, episode in (
        (FORCED, 4, long_episode),
        (replace(FORCED, lost_score=5.0), 5, replace(long_episode, cameras=[FRONT])),
    ):
        step = GroundingStep(detector, segmenter, cfg)
        res, det_hook, img_hook = _counted_run(step, episode)
        assert_valid_rows(res, episode)
        for cam in episode.cameras:
            calls = res.calls.per_camera[cam]
            assert calls["detector"] == expect_det <= 5
            rows = [r for r in res.results if r.camera == cam]
            det_frames = [r.frame_index for r in rows if r.source == "detection"]
            # One video step per frame (the first seed instead of a step), plus one seed per re-seed.
            assert calls["segmenter_video"] == 100 + len(det_frames) - 1
            if cfg.lost_score <= 0:
                # The track holds: frame 0 seeds it; a later keyframe re-seeds it only where its hit does
                # not overlap the tracked box (random weights: that varies, but only ever on keyframes).
                assert det_frames[0] == 0 and set(det_frames) <= {0, 25, 50, 75}
                assert all(r.source == "track" for r in rows if r.frame_index not in det_frames)
            else:
                # Lost everywhere: keyframes 0, 25, 50, 75 and the one re-detection at the first lost
                # frame (1) re-seed the track; every other frame is recorded as lost, never filled in.
                assert det_frames == [0, 1, 25, 50, 75]
                assert all(r.reason == "lost" for r in rows if r.source == "none")
                assert sum(r.source == "none" for r in rows) == 95
        # The hooks see the same number of frames through the real forward passes.
        assert det_hook.frames == res.calls.detector == len(episode.cameras) * expect_det
        assert img_hook.frames == res.calls.segmenter_image


def test_not_found_is_recorded_and_never_guessed(detector, segmenter, long_episode):
    step = GroundingStep(detector, segmenter, replace(FORCED, box_threshold=1.0))
    res, det_hook, img_hook = _counted_run(step, long_episode)
    table = assert_valid_rows(res, long_episode)
    assert res.frames_without_target() == 200 and not any(r.has_target for r in res.results)
    assert {r.reason for r in res.results} == {"not_detected"}
    assert res.calls.per_camera[FRONT] == {
        "detector": 4,
        "detector_batches": 1,
        "segmenter_image": 0,
        "segmenter_video": 0,
    }
    assert det_hook.calls == 2 and img_hook.calls == 0
    assert sum(table.column("token_count").to_pylist()) == 0


def test_a_confirmed_track_is_not_reseeded(detector, segmenter):
    """`match_iou` 0: every keyframe hit confirms the live track (IoU >= 0), so only the first keyframe
    seeds; `match_iou` above 1: no hit can confirm it, so every keyframe re-seeds (drift correction)."""
    ep = make_episode(seed=4, n_frames=60, task=3, cameras={FRONT: (96, 128)})
    episode = GroundingEpisode(0, subtasks_for(0, 60, [(0, 59)], ["white mug"]), ep.frames, [FRONT])
    cfg = replace(FORCED, redetect_every=20)
    keep = GroundingStep(detector, segmenter, replace(cfg, match_iou=0.0)).ground(episode)
    assert [r.frame_index for r in keep.results if r.source == "detection"] == [0]
    assert keep.calls.segmenter_image == 1 and keep.calls.detector == 3
    reseed = GroundingStep(detector, segmenter, replace(cfg, match_iou=1.01)).ground(episode)
    assert [r.frame_index for r in reseed.results if r.source == "detection"] == [0, 20, 40]
    assert reseed.calls.segmenter_image == 3 and reseed.calls.detector == 3


class BlindWhenDark:
    """The real tiny detector, except that it reports nothing on an all-black frame. A stand-in for what a
    trained detector does when the object is out of view: random weights report boxes everywhere, so
    this one rule is imposed on top of the real model's output (the model still runs on every frame)."""

    def __init__(self, inner):
        self.inner = inner
        self.model_id, self.weights_sha256, self.stats = inner.model_id, inner.weights_sha256, inner.stats

    def detect(self, images, phrase, *, box_threshold, text_threshold):
        hits = self.inner.detect(images, phrase, box_threshold=box_threshold, text_threshold=text_threshold)
        return [[] if not np.asarray(im).any() else h for im, h in zip(images, hits, strict=True)]


def test_first_good_detection_mid_subtask_propagates_backwards(detector, segmenter):
    ep = make_episode(seed=1, n_frames=50, task=1, cameras={FRONT: (96, 128)})
    frames = ep.frames[FRONT].copy()
    frames[:25] = 0  # the camera sees nothing until frame 25
    subtasks = subtasks_for(0, 50, [(0, 49)], ["green block"])
    episode = GroundingEpisode(0, subtasks, {FRONT: frames}, [FRONT])
    res = GroundingStep(BlindWhenDark(detector), segmenter, FORCED).ground(episode)
    assert_valid_rows(res, episode)
    src = [r.source for r in res.results]
    assert src[25] == "detection" and res.calls.detector == 2  # keyframes 0 (dark) and 25
    assert set(src[:25]) == {"track"}  # carried backwards from frame 25 to frame 0
    assert set(src[26:]) == {"track"}


def test_same_phrase_twice_takes_an_instance_not_already_placed(detector, segmenter):
    """Two subtasks with the same target ("both moka pots"): the second seeds with the best-ranked hit
    that does not overlap where the first subtask left its object."""
    ep = make_episode(seed=3, n_frames=40, task=0, cameras={FRONT: (96, 128)})
    subtasks = subtasks_for(0, 40, [(0, 19), (20, 39)], ["red cube", "the red cube"])
    episode = GroundingEpisode(0, subtasks, {FRONT: ep.frames[FRONT]}, [FRONT])
    # Any overlap counts as "placed", so the rule visibly removes hits.
    cfg = replace(FORCED, redetect_every=20, placed_iou=1e-6)
    res = GroundingStep(detector, segmenter, cfg).ground(episode)
    assert_valid_rows(res, episode)
    first = [r for r in res.results if r.subtask_index == 0 and r.has_target]
    placed_box = first[-1].box
    hits = detector.detect([ep.frames[FRONT][20]], "red cube", box_threshold=0.0, text_threshold=0.0)[0]
    allowed = rank_instances(hits, placed=[placed_box], placed_iou=1e-6)
    second_seed = res.results[20]
    if allowed:
        assert second_seed.source == "detection" and second_seed.box == allowed[0].box
        assert allowed[0].box != hits[0].box or not any(
            min(h.box[2], placed_box[2]) > max(h.box[0], placed_box[0]) for h in hits[:1]
        )
    else:
        assert not second_seed.has_target and second_seed.reason in ("not_detected", "bad_seed")


def test_step_record_for_the_manifest(detector, segmenter):
    step = GroundingStep(detector, segmenter, FORCED)
    rec = step.record()
    assert rec.name == "grounding" and rec.version == GroundingStep.version
    assert rec.model_ids == [detector.model_id, segmenter.model_id]
    assert rec.weight_hashes[detector.model_id] == detector.weights_sha256
    assert rec.config["redetect_every"] == 25
    assert rec.config["token_mask"] == TokenMaskRule().model_dump() and rec.config["token_mask"]["tau"] == 0.5
    other = GroundingStep(detector, segmenter, replace(FORCED, redetect_every=10)).record()
    assert other.config_hash != rec.config_hash


def test_bad_input_is_named():
    ep = make_episode(seed=0, n_frames=10)
    subtasks = subtasks_for(3, 10, [(0, 9)], ["red cube"])
    with pytest.raises(ValueError, match="episode 3: no frames for camera observation.images.side"):
        GroundingEpisode(3, subtasks, ep.frames, ["observation.images.side"])
    with pytest.raises(
        ValueError, match="episode 3 camera observation.images.front: 5 frames, subtasks cover 10"
    ):
        GroundingEpisode(3, subtasks, {FRONT: ep.frames[FRONT][:5]}, [FRONT])
    with pytest.raises(ValueError, match="redetect_every"):
        GroundingConfig(redetect_every=0)


def test_step_over_the_pipeline_work_item_and_its_cache_entry(detector, segmenter):
    """`run(work)` is `ground` as store rows (token masks apart) with the model calls the summary counts;
    its cache entry keeps rows and reasons, and loading it remakes the token masks under the step's own
    rule, so a changed tau or dilation re-runs no detector or SAM2 (and keys the same cache folder)."""
    from types import SimpleNamespace

    from sam3d.annotate.pipeline.step import EpisodeWork, step_key
    from sam3d.schemas.manifest import TokenMaskRule

    ep = make_episode(seed=1, n_frames=12, task=0)
    subtasks = subtasks_for(0, ep.length, [(0, 5), (6, 11)], ["red cube", "blue bowl"], ep.instruction)
    step = GroundingStep(detector, segmenter, replace(FORCED, redetect_every=6))
    work = EpisodeWork(
        SimpleNamespace(episode_index=0), ep.frames, tuple(ep.frames), 7, {"subtasks": subtasks}
    )
    out = step.run(work)
    direct = step.ground(GroundingEpisode(0, subtasks, ep.frames, list(ep.frames), index_start=7))
    want_rows = [{k: v for k, v in r.to_row().items() if k != "token_mask"} for r in direct.results]
    assert out.value.rows == want_rows and out.value.reasons == [r.reason for r in direct.results]
    np.testing.assert_array_equal(out.value.token_masks, np.stack([r.token_mask for r in direct.results]))
    c = direct.calls
    assert out.calls == {"detector": c.detector, "segmenter": c.segmenter_image + c.segmenter_video}
    assert set(out.seconds) == {"detector", "segmenter"}

    loaded = step.load(step.dump(out.value))
    assert loaded.rows == out.value.rows
    np.testing.assert_array_equal(loaded.token_masks, out.value.token_masks)
    wider = GroundingStep(
        detector, segmenter, replace(step.settings, token_mask=TokenMaskRule(tau=0.0, dilation=1))
    )
    assert step_key(wider) == step_key(step) and wider.record().config_hash != step.record().config_hash
    grown = wider.load(step.dump(out.value)).token_masks
    assert (grown >= loaded.token_masks).all() and grown.sum() > loaded.token_masks.sum()
    assert not grown[[not r["has_target"] for r in loaded.rows]].any()  # no target: no object token
    assert step.version == "1+1" and step_key(step).startswith("grounding-v1+1-")
