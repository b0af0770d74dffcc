"""Open-vocabulary detectors: Grounding DINO (transformers, the default) and YOLO-World (ultralytics,
optional). Both take a batch of frames of one camera and one target phrase and return, per frame, the
detections that pass the thresholds, best first."""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from sam3d.annotate.grounding.instances import Detection
from sam3d.annotate.grounding.models import (
    CallStats,
    LoadedModel,
    ModelLoadError,
    inference_context,
    load_pretrained_strict,
    open_checkpoint,
    quiet_transformers,
)
from sam3d.annotate.grounding.tensors import frames_to_device

DEFAULT_DETECTOR = "IDEA-Research/grounding-dino-base"


class Detector(Protocol):
    model_id: str
    weights_sha256: str
    stats: CallStats

    def detect(
        self, images: Sequence[np.ndarray], phrase: str, *, box_threshold: float, text_threshold: float
    ) -> list[list[Detection]]:
        """`N` frames (`H W 3` uint8 RGB, one camera) -> per frame the hits for `phrase`, best first."""
        ...


def grounding_prompt(phrase: str) -> str:
    """Grounding DINO's prompt form: lowercase, ending with a period."""
    return phrase.strip().lower().rstrip(".").strip() + "."


@dataclass
class GroundingDinoDetector(LoadedModel):
    """`GroundingDinoForObjectDetection` + its processor, loaded once (see `load_detector` below)."""

    model: Any
    processor: Any
    stats: CallStats = field(default_factory=CallStats)

    def _phrase_positions(self, input_ids) -> np.ndarray:
        # The positions of the phrase's own word pieces: not [CLS]/[SEP]/[PAD] and not the closing '.'.
        tok = self.processor.tokenizer
        skip = set(tok.all_special_ids) | {tok.convert_tokens_to_ids(".")}
        ids = input_ids.tolist()
        return np.array([i for i, t in enumerate(ids) if t not in skip], dtype=np.int64)

    def detect(
        self, images: Sequence[np.ndarray], phrase: str, *, box_threshold: float, text_threshold: float
    ) -> list[list[Detection]]:
        """Grounding DINO's own selection (`post_process_grounded_object_detection`): a query is kept when
        its best token probability exceeds `box_threshold`; here it must also give one of the phrase's
        own word pieces more than `text_threshold` (a hit on '.' or [SEP] alone is not the phrase)."""
        import torch

        prompt = grounding_prompt(phrase)
        out: list[list[Detection]] = []
        for start in range(0, len(images), self.batch_size):
            chunk = images[start : start + self.batch_size]
            t0 = time.perf_counter()
            # One uint8 copy per batch; the processor resizes, normalises and pads on the model's device.
            pixels = frames_to_device(chunk, self.device)
            inputs = self.processor(
                images=pixels,
                text=[prompt] * len(chunk),
                return_tensors="pt",
                device=self.device,
                input_data_format="channels_first",
            )
            inputs = {k: v.to(self.device) for k, v in inputs.items()}
            inputs["pixel_values"] = inputs["pixel_values"].to(self.dtype or torch.float32)
            with inference_context(self.device, self.dtype):
                outputs = self.model(**inputs)
            hits = self._select(outputs, inputs["input_ids"][0], pixels, box_threshold, text_threshold)
            out.extend(
                [sorted(d, key=lambda d: (-d.score, d.box)) for d in self._as_detections(hits, phrase)]
            )
            self.stats.add(len(chunk), time.perf_counter() - t0)
        return out

    def _select(self, outputs, input_ids, pixels, box_threshold: float, text_threshold: float):
        """The whole batch at once, on the device: (kept xyxy pixel boxes `K 4`, their scores `K`, hits per
        frame `N`). Only these cross to the host."""
        import torch

        probs = torch.sigmoid(outputs.logits.float())  # N Q T
        boxes = outputs.pred_boxes.float()  # N Q 4, (cx, cy, w, h) relative to the image
        positions = torch.from_numpy(self._phrase_positions(input_ids.cpu())).to(probs.device)
        scores = probs.max(dim=-1).values  # N Q
        if positions.numel():
            text_hit = (probs[:, :, positions] > text_threshold).any(dim=-1)
        else:
            text_hit = torch.zeros_like(scores, dtype=torch.bool)
        cx, cy, bw, bh = boxes.unbind(-1)
        xyxy = torch.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], dim=-1)
        hw = torch.tensor([p.shape[-2:] for p in pixels], dtype=xyxy.dtype, device=xyxy.device)  # N 2
        whwh = hw[:, [1, 0, 1, 0]][:, None, :]  # N 1 4
        xyxy = torch.minimum(torch.clamp(xyxy * whwh, min=0), whwh)
        keep = (scores > box_threshold) & text_hit
        keep &= (xyxy[..., 2] > xyxy[..., 0]) & (xyxy[..., 3] > xyxy[..., 1])
        return xyxy[keep], scores[keep], keep.sum(dim=1)

    @staticmethod
    def _as_detections(hits, phrase: str) -> list[list[Detection]]:
        boxes, scores, per_frame = hits
        boxes, scores, per_frame = boxes.tolist(), scores.tolist(), per_frame.tolist()
        out, i = [], 0
        for n in per_frame:
            out.append(
                [
                    Detection(box=tuple(float(v) for v in b), score=float(s), label=phrase)
                    for b, s in zip(boxes[i : i + n], scores[i : i + n], strict=True)
                ]
            )
            i += n
        return out


@dataclass
class YoloWorldDetector:
    """YOLO-World through ultralytics, an optional extra (AGPL-3.0, not installed by default).

    Offline limits: only a local `.pt` loads without network (a bare model name makes ultralytics
    download it from GitHub). Setting a new phrase (`set_classes`) needs OpenAI CLIP, which ultralytics
    installs from GitHub and whose weights it downloads, so offline only phrases already baked into the
    `.pt` work (call `set_classes([...])` and `save()` once on a networked machine)."""

    model: Any
    model_id: str
    weights_sha256: str
    device: str = "cpu"
    batch_size: int = 16
    stats: CallStats = field(default_factory=CallStats)

    @classmethod
    def load(cls, path: str | os.PathLike, *, device: str = "cpu", batch_size: int = 16) -> YoloWorldDetector:
        try:
            from ultralytics import YOLOWorld
        except ImportError as e:
            raise ModelLoadError(
                "YOLO-World needs the optional package 'ultralytics' (AGPL-3.0), which is not installed: "
                "`pip install ultralytics` (and accept its licence), or use Grounding DINO (the default)"
            ) from e
        p = Path(path)
        if not p.is_file():
            raise ModelLoadError(
                f"YOLO-World {path}: no such file; pass a local .pt (a bare name would be downloaded)"
            )
        from sam3d.schemas.fileio import sha256_file

        return cls(
            model=YOLOWorld(str(p)),
            model_id=str(p),
            weights_sha256=sha256_file(p),
            device=device,
            batch_size=batch_size,
        )

    def _class_index(self, phrase: str) -> int:
        names = dict(getattr(self.model, "names", {}) or {})
        for idx, name in names.items():
            if str(name).strip().lower() == phrase.strip().lower():
                return int(idx)
        try:
            self.model.set_classes([phrase])
        except Exception as e:  # ultralytics raises whatever its CLIP install/download raised
            raise ModelLoadError(
                f"YOLO-World {self.model_id}: setting the phrase {phrase!r} needs CLIP text features, which "
                f"ultralytics fetches from the network ({type(e).__name__}: {e}); bake the phrases into the "
                "checkpoint on a networked machine (set_classes + save) or use Grounding DINO"
            ) from e
        return 0

    def detect(
        self, images: Sequence[np.ndarray], phrase: str, *, box_threshold: float, text_threshold: float
    ) -> list[list[Detection]]:
        """`text_threshold` does not apply (YOLO-World scores a box per class)."""
        cls_idx = self._class_index(phrase)
        out: list[list[Detection]] = []
        for start in range(0, len(images), self.batch_size):
            # ultralytics reads numpy frames as OpenCV BGR.
            chunk = [
                np.ascontiguousarray(np.asarray(im)[..., ::-1])
                for im in images[start : start + self.batch_size]
            ]
            t0 = time.perf_counter()
            results = self.model.predict(chunk, conf=box_threshold, device=self.device, verbose=False)
            for r in results:
                b = r.boxes
                dets = [
                    Detection(box=tuple(float(v) for v in xyxy), score=float(s), label=phrase)
                    for xyxy, s, c in zip(b.xyxy.tolist(), b.conf.tolist(), b.cls.tolist(), strict=True)
                    if int(c) == cls_idx
                ]
                out.append(sorted(dets, key=lambda d: (-d.score, d.box)))
            self.stats.add(len(chunk), time.perf_counter() - t0)
        return out


def load_detector(
    path_or_id: str | os.PathLike = DEFAULT_DETECTOR,
    *,
    device: str | None = "auto",
    dtype: str | None = "auto",
    batch_size: int = 16,
) -> GroundingDinoDetector:
    """A Grounding DINO checkpoint (hub id or folder) -> `GroundingDinoDetector`, loaded once, ready."""
    from transformers import GroundingDinoForObjectDetection, GroundingDinoProcessor

    folder, dev, torch_dtype = open_checkpoint(
        path_or_id, "detector", ("grounding-dino",), device, dtype, need_tokenizer=True
    )
    model = load_pretrained_strict(GroundingDinoForObjectDetection, folder, "detector", torch_dtype, dev)
    with quiet_transformers():
        processor = GroundingDinoProcessor.from_pretrained(folder.folder)
    return GroundingDinoDetector.from_folder(
        folder, dev, torch_dtype, batch_size, model=model, processor=processor
    )
