"""The models fed on their own device (issue 16, item 3) give what the host path gave, on CPU.

Each test runs the tiny preset's real models through the current code and through a copy of the host path
it replaced (processors fed numpy frames on the CPU, post-processing frame by frame: `_host_*` below) on
the same frames. Tolerance: none. Boxes, scores, logits and masks are compared bit for bit, RLE and token
masks for equality (on CPU both paths run the same kernels on the same uint8 values).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sam3d.annotate.grounding.detect import grounding_prompt
from sam3d.annotate.grounding.instances import Detection, mask_box
from sam3d.annotate.grounding.models import inference_context
from sam3d.annotate.grounding.tensors import frames_to_device, mask_stats, rle_encode_batch
from sam3d.schemas import codec

PHRASE = "red cube"


def _frames(n: int, shape=(96, 128, 3), seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, shape, dtype=np.uint8) for _ in range(n)]


def _host_detect(det, images, phrase, box_threshold, text_threshold):
    """The detector's path before issue 16: numpy frames into the processor, post-processing per frame."""
    prompt = grounding_prompt(phrase)
    chunk = [np.asarray(im) for im in images]
    inputs = det.processor(images=chunk, text=[prompt] * len(chunk), return_tensors="pt")
    with inference_context("cpu", None):
        outputs = det.model(**inputs)
    probs = torch.sigmoid(outputs.logits.float()).cpu()
    boxes = outputs.pred_boxes.float().cpu()
    positions = torch.from_numpy(det._phrase_positions(inputs["input_ids"][0].cpu()))
    out = []
    for i, img in enumerate(chunk):
        h, w = img.shape[:2]
        scores = probs[i].max(dim=-1).values
        text_hit = (probs[i][:, positions] > text_threshold).any(dim=-1)
        keep = (scores > box_threshold) & text_hit
        cx, cy, bw, bh = boxes[i][keep].unbind(-1)
        xyxy = torch.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], dim=-1)
        xyxy = xyxy * torch.tensor([w, h, w, h], dtype=xyxy.dtype)
        xyxy[:, 0::2] = xyxy[:, 0::2].clamp(0, w)
        xyxy[:, 1::2] = xyxy[:, 1::2].clamp(0, h)
        dets = [
            Detection(box=tuple(float(v) for v in b), score=float(s), label=phrase)
            for b, s in zip(xyxy.tolist(), scores[keep].tolist(), strict=True)
            if b[2] > b[0] and b[3] > b[1]
        ]
        out.append(sorted(dets, key=lambda d: (-d.score, d.box)))
    return out


def _host_box_masks(seg, images, boxes):
    inputs = seg.image_processor(
        images=[np.asarray(im) for im in images], input_boxes=[[list(b)] for b in boxes], return_tensors="pt"
    )
    with inference_context("cpu", None):
        res = seg.image_model(
            pixel_values=inputs["pixel_values"], input_boxes=inputs["input_boxes"], multimask_output=False
        )
    masks = seg.image_processor.post_process_masks(
        list(res.pred_masks.float().cpu()), inputs["original_sizes"], mask_threshold=0.0
    )
    return [
        (
            m[0, 0].numpy().astype(bool),
            float(res.iou_scores[i].flatten()[0]),
            float(res.object_score_logits[i].flatten()[0]),
        )
        for i, m in enumerate(masks)
    ]


@pytest.mark.parametrize("thresholds", [(0.0, 0.0), (0.5, 0.3)])
def test_detector_equals_the_host_path(detector, thresholds):
    # Two frame sizes in one batch: padding, and the per-frame scale of the relative boxes.
    imgs = _frames(3) + _frames(1, (80, 120, 3), seed=1)
    ours = detector.detect(imgs, PHRASE, box_threshold=thresholds[0], text_threshold=thresholds[1])
    ref = _host_detect(detector, imgs, PHRASE, *thresholds)
    assert ours == ref  # Detection equality: every box coordinate and score bit for bit
    assert sum(map(len, ref)) > 0 or thresholds[0] > 0


def test_sam2_box_masks_equal_the_host_path(segmenter):
    imgs = _frames(3, seed=2)
    boxes = [(10.0, 12.0, 70.0, 60.0), (0.0, 0.0, 128.0, 96.0), (40.5, 30.25, 41.5, 31.75)]
    ours = segmenter.box_masks(imgs, boxes)
    ref = _host_box_masks(segmenter, imgs, boxes)
    for seed, (mask, iou, logit) in zip(ours, ref, strict=True):
        assert seed.mask.dtype == bool and np.array_equal(seed.mask, mask)
        assert (seed.iou_score, seed.object_logit) == (iou, logit)
    assert any(m.any() for m, _, _ in ref)  # the comparison covers non-empty masks


def test_sam2_video_steps_equal_the_host_path(segmenter):
    """A seeded track stepped 5 frames: each mask and object logit as the host path made them (numpy
    frames through the video processor on the CPU, masks post-processed by the processor)."""
    frames = np.stack(_frames(6, seed=3))
    seed = segmenter.box_masks([frames[0]], [(20.0, 20.0, 90.0, 70.0)])[0].mask

    class HostTrack(type(segmenter.open_track(frames, 0, 1))):
        def _pixels(self, local):
            lo, hi = min(local), max(local) + 1
            block = np.asarray(self.frames[self.start + lo : self.start + hi])
            proc = self.seg.video_processor.video_processor(
                videos=[[block[t - lo] for t in local]], return_tensors="pt"
            )
            return proc["pixel_values_videos"][0]

        def step(self, t, reverse=False):
            self._ensure_features(t)
            with inference_context("cpu", None):
                out = self.seg.video_model(inference_session=self.session, frame_idx=t, reverse=reverse)
            masks = self.seg.video_processor.post_process_masks(
                [out.pred_masks.float().cpu()], original_sizes=[[self.height, self.width]], mask_threshold=0.0
            )
            return masks[0][0, 0].numpy().astype(bool), float(out.object_score_logits.flatten()[0])

    ours, ref = segmenter.open_track(frames, 0, 6), HostTrack(segmenter, frames, 0, 6)
    for tr in (ours, ref):
        tr.seed(0, seed)
    steps = []
    for t in range(1, 6):
        m, logit = ours.step(t)
        m_ref, logit_ref = ref.step(t)
        assert np.array_equal(m, m_ref) and logit == logit_ref, t
        steps.append(m)
    assert any(m.any() for m in steps)
    # The tracker's own entry point: a tensor seed, the mask left on the device with its area and box.
    on_device = segmenter.open_track(frames, 0, 6)
    on_device.seed(0, torch.from_numpy(seed))
    tm = on_device.step_on_device(1)
    assert isinstance(tm.mask, torch.Tensor) and np.array_equal(tm.mask.numpy(), steps[0])
    assert tm.area == int(steps[0].sum()) and tm.box == mask_box(steps[0])


def test_batched_rle_and_mask_stats_equal_the_host_functions():
    rng = np.random.default_rng(4)
    cases = [rng.random((5, 17, 23)) < p for p in (0.02, 0.5, 0.97)]
    edge = np.zeros((4, 9, 7), bool)
    edge[1] = True  # all set: the RLE opens with an empty zero run
    edge[2, 0, 0] = True  # first pixel only
    edge[3, -1, -1] = True  # last pixel only
    for masks in [*cases, edge]:
        t = torch.from_numpy(masks)
        assert rle_encode_batch(t) == [codec.rle_encode(m) for m in masks]
        assert mask_stats(t) == [(int(m.sum()), mask_box(m)) for m in masks]
    assert rle_encode_batch(torch.zeros((0, 4, 4), dtype=torch.bool)) == []


def test_frames_cross_once_per_batch_as_uint8():
    imgs = _frames(3) + _frames(2, (80, 120, 3), seed=1)
    out = frames_to_device(imgs, "cpu")
    assert [tuple(t.shape) for t in out] == [(3, 96, 128)] * 3 + [(3, 80, 120)] * 2
    assert all(t.dtype == torch.uint8 for t in out)
    assert all(np.array_equal(t.permute(1, 2, 0).numpy(), im) for t, im in zip(out, imgs, strict=True))
    # One copy per frame size: the frames of a size are views of one block.
    assert out[0].untyped_storage().data_ptr() == out[2].untyped_storage().data_ptr()
