"""The `tiny` preset: the real architectures (GroundingDinoForObjectDetection, Sam2VideoModel, whose folder
Sam2Model also loads) built tiny with random weights, saved with `save_pretrained` (with a small local BERT
tokenizer for Grounding DINO), and loaded back by the same `load_detector` / `load_segmenter` a real
checkpoint takes.
"""

from __future__ import annotations

import os
import string
from dataclasses import dataclass
from pathlib import Path

from sam3d.annotate.grounding.models import ModelLoadError, quiet_transformers, resolve_model_folder
from sam3d.schemas.fileio import atomic_dir

TINY_DETECTOR_DIR = "grounding-dino-tiny-random"
TINY_SEGMENTER_DIR = "sam2.1-tiny-random"

# Enough word pieces that any lowercase English phrase tokenises without [UNK].
_TINY_WORDS = [
    "red",
    "blue",
    "green",
    "yellow",
    "white",
    "black",
    "orange",
    "cube",
    "bowl",
    "block",
    "plate",
    "mug",
    "box",
    "pot",
    "moka",
    "stove",
    "basket",
    "drawer",
    "cup",
    "object",
    "robot",
    "gripper",
    "arm",
]


def _tiny_vocab() -> dict[str, int]:
    tokens = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", ",", "-", "'"]
    tokens += list(string.ascii_lowercase) + list(string.digits)
    tokens += ["##" + c for c in string.ascii_lowercase + string.digits]
    tokens += _TINY_WORDS
    return {t: i for i, t in enumerate(dict.fromkeys(tokens))}


def _swin_backbone(embed_dim: int, depths, num_heads, window_size: int, image_size: int) -> dict:
    """Grounding DINO's Swin backbone config: its last three stages are the detector's feature levels."""
    return dict(
        model_type="swin",
        embed_dim=embed_dim,
        depths=depths,
        num_heads=num_heads,
        window_size=window_size,
        image_size=image_size,
        out_indices=[2, 3, 4],
        out_features=["stage2", "stage3", "stage4"],
    )


def _sam2_vision(image: int, embed_dim_per_stage: list[int], **hiera) -> dict:
    """SAM2's vision config over a Hiera backbone at `image` px: the FPN takes the stages' widths, the
    last stage's first, and feature maps at strides 4, 8 and 16."""
    return dict(
        backbone_config=dict(
            model_type="sam2_hiera_det_model",
            image_size=[image, image],
            embed_dim_per_stage=embed_dim_per_stage,
            **hiera,
        ),
        backbone_channel_list=embed_dim_per_stage[::-1],
        backbone_feature_sizes=[[image // 4] * 2, [image // 8] * 2, [image // 16] * 2],
    )


def _tiny_detector(seed: int):
    import torch
    from transformers import (
        BertTokenizer,
        GroundingDinoConfig,
        GroundingDinoForObjectDetection,
        GroundingDinoImageProcessor,
        GroundingDinoProcessor,
    )

    vocab = _tiny_vocab()
    config = GroundingDinoConfig(
        backbone_config=_swin_backbone(16, [1, 1, 1, 1], [1, 1, 1, 1], window_size=4, image_size=64),
        text_config=dict(
            model_type="bert",
            vocab_size=len(vocab),
            hidden_size=32,
            num_hidden_layers=1,
            num_attention_heads=2,
            intermediate_size=64,
            max_position_embeddings=64,
        ),
        # decoder_layers >= 2: post_init ties bbox_embed across decoder layers and fails with one.
        d_model=32,
        num_queries=20,
        encoder_layers=1,
        decoder_layers=2,
        encoder_ffn_dim=64,
        decoder_ffn_dim=64,
        encoder_attention_heads=2,
        decoder_attention_heads=2,
        num_feature_levels=4,
        encoder_n_points=2,
        decoder_n_points=2,
        max_text_len=64,
    )
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        model = GroundingDinoForObjectDetection(config).eval()
    processor = GroundingDinoProcessor(
        image_processor=GroundingDinoImageProcessor(size={"shortest_edge": 96, "longest_edge": 128}),
        tokenizer=BertTokenizer(vocab=vocab),
    )
    return model, processor


def _tiny_segmenter(seed: int):
    import torch
    from transformers import Sam2ImageProcessor, Sam2VideoConfig, Sam2VideoModel, Sam2VideoProcessor
    from transformers.models.sam2_video.configuration_sam2_video import Sam2VideoMaskDecoderConfig
    from transformers.models.sam2_video.video_processing_sam2_video import Sam2VideoVideoProcessor

    hidden, image = 128, 128
    vision = _sam2_vision(
        image,
        [16, 32, 64, 128],
        hidden_size=16,
        blocks_per_stage=[1, 1, 2, 1],
        num_attention_heads_per_stage=[1, 1, 1, 1],
        window_size_per_stage=[4, 4, 4, 4],
        # A global block must not open a query-pooled stage (window 0 // stride divides by zero).
        global_attention_blocks=[3],
        window_positional_embedding_background_size=[2, 2],
    )
    vision["fpn_hidden_size"] = hidden
    config = Sam2VideoConfig(
        vision_config=vision,
        prompt_encoder_config=dict(
            hidden_size=hidden, image_size=image, patch_size=16, mask_input_channels=4
        ),
        # An object, not a dict: transformers 5.5's Sam2VideoConfig builds a *prompt-encoder* config from a
        # mask-decoder dict (configuration_sam2_video.py, __post_init__).
        mask_decoder_config=Sam2VideoMaskDecoderConfig(
            hidden_size=hidden, mlp_dim=64, num_attention_heads=2, iou_head_hidden_dim=32
        ),
        image_size=image,
        num_maskmem=3,
        memory_attention_hidden_size=hidden,
        memory_attention_num_layers=1,
        memory_attention_rope_feat_sizes=[image // 16] * 2,
        memory_encoder_hidden_size=hidden,
        # 64 is hard-wired in the memory attention (kv_in_dim); the hidden size must be >= 2 x 64.
        memory_encoder_output_channels=64,
        mask_downsampler_embed_dim=hidden,
        memory_fuser_embed_dim=hidden,
    )
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        model = Sam2VideoModel(config).eval()
    # Random weights put the object-score logit within +-0.01 of zero, and its sign (SAM2 blanks the mask
    # below zero) then flips with the seed and the input. A +1 output bias makes the tiny tracker report
    # the object present, so the propagation path runs; tests force a lost track through `lost_score`.
    with torch.no_grad():
        model.mask_decoder.pred_obj_score_head.proj_out.bias.add_(1.0)
    processor = Sam2VideoProcessor(
        image_processor=Sam2ImageProcessor(
            size={"height": image, "width": image}, mask_size={"height": image // 4, "width": image // 4}
        ),
        video_processor=Sam2VideoVideoProcessor(size={"height": image, "width": image}),
    )
    return model, processor


def _save_atomic(folder: Path, build) -> Path:
    """Build into a temporary sibling folder and rename it into place, so a killed build leaves nothing
    that looks like a checkpoint."""
    with atomic_dir(folder) as tmp:
        model, processor = build()
        with quiet_transformers():
            model.save_pretrained(tmp)
            processor.save_pretrained(tmp)
    return folder


def build_tiny_detector(folder: str | os.PathLike, seed: int = 0) -> Path:
    """Write a tiny random-weight Grounding DINO (with its tokenizer and processor) to `folder`."""
    return _save_atomic(Path(folder), lambda: _tiny_detector(seed))


def build_tiny_segmenter(folder: str | os.PathLike, seed: int = 0) -> Path:
    """Write a tiny random-weight SAM2.1 video checkpoint (Sam2Model loads it too) to `folder`."""
    return _save_atomic(Path(folder), lambda: _tiny_segmenter(seed))


@dataclass(frozen=True)
class TinyModels:
    detector: Path
    segmenter: Path


def build_tiny(root: str | os.PathLike, seed: int = 0, overwrite: bool = False) -> TinyModels:
    """The `tiny` preset under `root` (reused when already complete): pass its paths to `load_*`."""
    root = Path(root)
    out = TinyModels(detector=root / TINY_DETECTOR_DIR, segmenter=root / TINY_SEGMENTER_DIR)
    for folder, builder, types, tok in (
        (out.detector, build_tiny_detector, ("grounding-dino",), True),
        (out.segmenter, build_tiny_segmenter, ("sam2_video",), False),
    ):
        if not overwrite:
            try:
                resolve_model_folder(folder, "tiny", types, need_tokenizer=tok)
                continue
            except ModelLoadError:
                pass
        builder(folder, seed)
    return out


# ---------------------------------------------------------------------------------------------------
# Real-size architectures with random weights, for the benchmarks: speed does not depend on the values.


def real_size_configs(sam_px: int = 1024):
    """(Grounding DINO base config: Swin-B window 12 + BERT-base; SAM2.1 hiera-large vision config dict)."""
    from transformers import GroundingDinoConfig

    gd = GroundingDinoConfig(
        backbone_config=_swin_backbone(128, [2, 2, 18, 2], [4, 8, 16, 32], window_size=12, image_size=384)
    )
    vision = _sam2_vision(
        sam_px,
        [144, 288, 576, 1152],
        hidden_size=144,
        num_attention_heads=2,
        blocks_per_stage=[2, 6, 36, 4],
        num_attention_heads_per_stage=[2, 4, 8, 16],
        window_size_per_stage=[8, 4, 16, 8],
        global_attention_blocks=[23, 33, 43],
        window_positional_embedding_background_size=[7, 7],
    )
    return gd, vision


def real_size_models(device: str, dtype, batch_size: int = 16):
    """Grounding DINO base and SAM2.1 hiera-large, random weights, with their processors at the real input
    sizes (800 x 1333 for the detector, 1024 px for SAM2) -> (`GroundingDinoDetector`, `Sam2Segmenter`),
    the wrappers the grounding step runs. The tokenizer is the tiny preset's (ids only feed embeddings)."""
    import torch
    from transformers import (
        BertTokenizer,
        GroundingDinoForObjectDetection,
        GroundingDinoImageProcessor,
        GroundingDinoProcessor,
        Sam2Config,
        Sam2ImageProcessor,
        Sam2Model,
        Sam2Processor,
        Sam2VideoConfig,
        Sam2VideoModel,
        Sam2VideoProcessor,
    )
    from transformers.models.sam2_video.video_processing_sam2_video import Sam2VideoVideoProcessor

    from sam3d.annotate.grounding.detect import GroundingDinoDetector
    from sam3d.annotate.grounding.segment import Sam2Segmenter

    gd_cfg, vision = real_size_configs()
    dt = None if dtype in (None, torch.float32) else dtype
    with torch.random.fork_rng():
        torch.manual_seed(0)
        gd = GroundingDinoForObjectDetection(gd_cfg).to(device, dtype or torch.float32).eval()
        img = Sam2Model(Sam2Config(vision_config=vision)).to(device, dtype or torch.float32).eval()
        vid = Sam2VideoModel(Sam2VideoConfig(vision_config=vision)).to(device, dtype or torch.float32).eval()
    detector = GroundingDinoDetector(
        model=gd,
        processor=GroundingDinoProcessor(
            image_processor=GroundingDinoImageProcessor(), tokenizer=BertTokenizer(vocab=_tiny_vocab())
        ),
        model_id="random/grounding-dino-base-config",
        weights_sha256="",
        device=device,
        dtype=dt,
        batch_size=batch_size,
    )
    segmenter = Sam2Segmenter(
        image_model=img,
        image_processor=Sam2Processor(image_processor=Sam2ImageProcessor()),
        video_model=vid,
        video_processor=Sam2VideoProcessor(
            image_processor=Sam2ImageProcessor(), video_processor=Sam2VideoVideoProcessor()
        ),
        model_id="random/sam2.1-hiera-large-config",
        weights_sha256="",
        device=device,
        dtype=dt,
        batch_size=batch_size,
    )
    return detector, segmenter
