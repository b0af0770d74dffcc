"""SAM2.1 through transformers: `Sam2Model` turns a box on a keyframe into a mask, `Sam2VideoModel` carries
a mask through the other frames of a subtask, forwards and backwards.

The video session is fed lazily: frames are read from the episode's frame source a chunk at a time in the
order they are tracked, their image features computed in one batched encoder pass and put in the
session's feature cache, so a subtask's frames are never all decoded or resized at once.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from sam3d.annotate.grounding.instances import Box
from sam3d.annotate.grounding.models import (
    CallStats,
    LoadedModel,
    inference_context,
    load_pretrained_strict,
    open_checkpoint,
    quiet_transformers,
)
from sam3d.annotate.grounding.tensors import frames_to_device, mask_stats

DEFAULT_SEGMENTER = "facebook/sam2.1-hiera-large"


class FrameSource(Protocol):
    """One camera's frames of an episode: `len()` frames, `source[a:b]` -> `T H W 3` uint8 RGB.
    A numpy array is one; a lazy decoder only has to support slicing."""

    def __len__(self) -> int: ...

    def __getitem__(self, index: slice) -> np.ndarray: ...


@dataclass(frozen=True)
class SeedMask:
    """Sam2Model's answer to a box prompt: the mask at frame resolution, SAM's predicted IoU and its
    object-presence logit."""

    mask: np.ndarray  # H W bool
    iou_score: float
    object_logit: float


def upsample_masks(low_res, sizes: Sequence[tuple[int, int]], threshold: float = 0.0):
    """SAM2's low-resolution mask logits `N 1 h w` -> `N H W` bool masks at each frame's size (`sizes`),
    as `Sam2ImageProcessor.post_process_masks` makes them (bilinear, align_corners=False, > threshold),
    one interpolation per frame size, on the logits' device."""
    import torch
    import torch.nn.functional as F

    low_res = low_res.float()
    out: list[Any] = [None] * len(sizes)
    by_size: dict[tuple[int, int], list[int]] = {}
    for i, hw in enumerate(sizes):
        by_size.setdefault((int(hw[0]), int(hw[1])), []).append(i)
    for hw, idx in by_size.items():
        sel = low_res[idx] if len(idx) < len(sizes) else low_res
        up = F.interpolate(sel, hw, mode="bilinear", align_corners=False)[:, 0] > threshold
        for j, i in enumerate(idx):
            out[i] = up[j]
    return torch.stack(out) if len(by_size) == 1 else out


@dataclass
class Sam2Segmenter(LoadedModel):
    """Both SAM2.1 models and their processors, loaded once from one checkpoint (`load_segmenter`)."""

    image_model: Any
    image_processor: Any
    video_model: Any
    video_processor: Any
    image_stats: CallStats = field(default_factory=CallStats)
    video_stats: CallStats = field(default_factory=CallStats)

    def box_masks(
        self, images: Sequence[np.ndarray], boxes: Sequence[Box], mask_threshold: float = 0.0
    ) -> list[SeedMask]:
        """One box per image (`H W 3` uint8 RGB) -> one mask per image, batched (host numpy masks; the
        grounding step keeps them on the device through `box_masks_on_device`)."""
        return [
            SeedMask(mask=m.cpu().numpy(), iou_score=i, object_logit=o)
            for m, i, o in self.box_masks_on_device(images, boxes, mask_threshold)
        ]

    def box_masks_on_device(
        self, images: Sequence[np.ndarray], boxes: Sequence[Box], mask_threshold: float = 0.0
    ) -> list[tuple[Any, float, float]]:
        """`box_masks` with each mask left on the model's device: (`H W` bool tensor, IoU, object logit)."""
        import torch

        if len(images) != len(boxes):
            raise ValueError(f"{len(images)} images but {len(boxes)} boxes")
        out: list[tuple[Any, float, float]] = []
        for start in range(0, len(images), self.batch_size):
            chunk = images[start : start + self.batch_size]
            chunk_boxes = [[list(map(float, b))] for b in boxes[start : start + self.batch_size]]
            t0 = time.perf_counter()
            pixels = frames_to_device(chunk, self.device)  # one uint8 copy; resized to 1024 px there
            inputs = self.image_processor(
                images=pixels,
                input_boxes=chunk_boxes,
                return_tensors="pt",
                device=self.device,
                input_data_format="channels_first",
            )
            pixel_values = inputs["pixel_values"].to(self.device, self.dtype or torch.float32)
            with inference_context(self.device, self.dtype):
                res = self.image_model(
                    pixel_values=pixel_values,
                    input_boxes=inputs["input_boxes"].to(self.device),
                    multimask_output=False,
                )
            sizes = [tuple(p.shape[-2:]) for p in pixels]
            masks = upsample_masks(res.pred_masks[:, 0, :1], sizes, mask_threshold)  # N H W bool
            scores = torch.stack(
                [res.iou_scores.flatten(1)[:, 0], res.object_score_logits.flatten(1)[:, 0]], dim=1
            )
            for m, (iou, logit) in zip(masks, scores.float().tolist(), strict=True):
                out.append((m, float(iou), float(logit)))
            self.image_stats.add(len(chunk), time.perf_counter() - t0)
        return out

    def open_track(self, frames: FrameSource, start: int, stop: int) -> Sam2Track:
        """A video session over `frames[start:stop]` (local frame t = source frame start + t)."""
        return Sam2Track(self, frames, start, stop)


class Sam2Track:
    """One object carried through one span of one camera by `Sam2VideoModel`.

    `seed(t, mask)` makes local frame t a conditioning frame holding `mask` (replacing whatever the tracker
    had said there); `step(t, reverse)` tracks frame t from the memory of the frames before it in the
    direction of travel. Call `plan(order)` first with the order frames will be visited, so image features
    are computed in batches ahead of use."""

    OBJ_ID = 1

    def __init__(self, segmenter: Sam2Segmenter, frames: FrameSource, start: int, stop: int):
        import torch
        from transformers.models.sam2_video.modeling_sam2_video import Sam2VideoInferenceSession

        self.seg = segmenter
        self.frames, self.start, self.n = frames, start, stop - start
        first = np.asarray(frames[start : start + 1])[0]
        self.height, self.width = first.shape[:2]
        dtype = segmenter.dtype or torch.float32
        n, track = self.n, self

        class _Session(Sam2VideoInferenceSession):
            # The stock session holds every preprocessed frame; this one knows the span's length and reads
            # a frame on demand (only hit if a frame's features were evicted before use).
            @property
            def num_frames(self) -> int:
                return n

            def get_frame(self, frame_idx: int):
                return track._pixels([frame_idx])[0]

        self.session = _Session(
            video=None,
            video_height=self.height,
            video_width=self.width,
            inference_device=segmenter.device,
            inference_state_device=segmenter.device,
            video_storage_device="cpu",
            dtype=dtype,
            max_vision_features_cache_size=segmenter.batch_size + 1,
        )
        self._order: list[int] = list(range(self.n))
        self._pos = {t: i for i, t in enumerate(self._order)}

    def plan(self, order: Sequence[int]) -> None:
        self._order = list(order)
        self._pos = {t: i for i, t in enumerate(self._order)}

    def _pixels(self, local: Sequence[int]):
        """Local frames -> SAM2's `T 3 1024 1024` input on the model's device (one uint8 copy, resized there)."""
        import torch

        lo, hi = min(local), max(local) + 1
        block = np.asarray(self.frames[self.start + lo : self.start + hi])
        video = torch.stack(frames_to_device([block[t - lo] for t in local], self.seg.device))
        proc = self.seg.video_processor.video_processor(
            videos=[video], return_tensors="pt", device=self.seg.device, input_data_format="channels_first"
        )
        return proc["pixel_values_videos"][0].to(self.seg.dtype or torch.float32)

    def _ensure_features(self, t: int) -> None:

        cache = self.session.cache
        if t in cache._vision_features:
            return
        i = self._pos.get(t)
        todo = [t] if i is None else self._order[i : i + self.seg.batch_size]
        t0 = time.perf_counter()
        pixels = self._pixels(todo).to(self.seg.device)
        with inference_context(self.seg.device, self.seg.dtype):
            feats = self.seg.video_model.get_image_features(pixels, return_dict=True)
        # Batched encoder pass, then one cache entry per frame in the layout `_prepare_vision_features`
        # reads: lists of (HW, 1, C) tensors.
        cache.clear_all()
        for j, frame_idx in enumerate(todo):
            cache.cache_vision_features(
                frame_idx,
                {
                    "vision_feats": [f[:, j : j + 1].clone() for f in feats.fpn_hidden_states],
                    "vision_pos_embeds": [p[:, j : j + 1].clone() for p in feats.fpn_position_encoding],
                },
            )
        self.seg.video_stats.seconds += time.perf_counter() - t0

    def seed(self, t: int, mask) -> None:
        """`mask`: `H W` bool, a numpy array or a tensor (kept on its device)."""

        s = self.session
        idx = s.obj_id_to_idx(self.OBJ_ID)
        # A frame already tracked would take the new mask as a mere correction (a non-conditioning
        # memory); forgetting the tracked output makes it a conditioning frame, as a fresh prompt is.
        s.frames_tracked_per_obj[idx].pop(t, None)
        s.output_dict_per_obj[idx]["non_cond_frame_outputs"].pop(t, None)
        s.output_dict_per_obj[idx]["cond_frame_outputs"].pop(t, None)
        self._ensure_features(t)
        t0 = time.perf_counter()
        self.seg.video_processor.add_inputs_to_inference_session(
            s, frame_idx=t, obj_ids=self.OBJ_ID, input_masks=_as_bool(mask)
        )
        with inference_context(self.seg.device, self.seg.dtype):
            self.seg.video_model(inference_session=s, frame_idx=t)
        self.seg.video_stats.add(1, time.perf_counter() - t0)

    def step(self, t: int, reverse: bool = False) -> tuple[np.ndarray, float]:
        """Track local frame t -> (`H W` bool mask, object-score logit; < 0 means SAM2 sees no object)."""
        out = self.step_on_device(t, reverse)
        return out.mask.cpu().numpy(), out.logit

    def step_on_device(self, t: int, reverse: bool = False) -> TrackedMask:
        """`step` with the mask left on the model's device and its area and box computed there: one small
        transfer per frame (what the tracker's decisions need), not the mask."""
        self._ensure_features(t)
        t0 = time.perf_counter()
        with inference_context(self.seg.device, self.seg.dtype):
            out = self.seg.video_model(inference_session=self.session, frame_idx=t, reverse=reverse)
        mask = upsample_masks(out.pred_masks[:1, :1], [(self.height, self.width)])[0]
        area, box, logit = mask_stats(mask[None], extra=out.object_score_logits.flatten()[:1])[0]
        self.seg.video_stats.add(1, time.perf_counter() - t0)
        return TrackedMask(mask, area, box, logit)


def _as_bool(mask):
    import torch

    return mask if isinstance(mask, torch.Tensor) else torch.from_numpy(np.asarray(mask, dtype=bool))


@dataclass(frozen=True)
class TrackedMask:
    """One tracked frame: the `H W` bool mask on the model's device, its area, tight box and SAM2's
    object-score logit (host numbers)."""

    mask: Any
    area: int
    box: Box | None
    logit: float


def load_segmenter(
    path_or_id: str | os.PathLike = DEFAULT_SEGMENTER,
    *,
    device: str | None = "auto",
    dtype: str | None = "auto",
    batch_size: int = 16,
) -> Sam2Segmenter:
    """A SAM2.1 checkpoint (hub id or folder) -> `Sam2Segmenter` with the image model (box -> mask) and the
    video model (propagation), both from the same weights file."""
    from transformers import Sam2Model, Sam2Processor, Sam2VideoModel, Sam2VideoProcessor

    folder, dev, torch_dtype = open_checkpoint(path_or_id, "segmenter", ("sam2_video", "sam2"), device, dtype)
    image_model = load_pretrained_strict(Sam2Model, folder, "segmenter", torch_dtype, dev)
    video_model = load_pretrained_strict(Sam2VideoModel, folder, "segmenter", torch_dtype, dev)
    with quiet_transformers():
        image_processor = Sam2Processor.from_pretrained(folder.folder)
        video_processor = Sam2VideoProcessor.from_pretrained(folder.folder)
    return Sam2Segmenter.from_folder(
        folder,
        dev,
        torch_dtype,
        batch_size,
        image_model=image_model,
        image_processor=image_processor,
        video_model=video_model,
        video_processor=video_processor,
    )
