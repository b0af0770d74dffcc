"""Loading the grounding models, one path for hub ids and local folders, and the `tiny` preset.

`load_detector(path_or_id)` / `load_segmenter(path_or_id)` take a local folder (a `save_pretrained` /
`huggingface-cli download` copy) or a hub repo id. A hub id is resolved to its snapshot folder in the
local Hugging Face cache (downloaded first when the hub is reachable), and from there both go through
the same checks: the folder must hold `config.json`, safetensors weights (every shard an index names),
the processor config and, for Grounding DINO, the tokenizer; each missing file is named in the error.
`from_pretrained` would fill missing weights with random values and only warn, so the loading info is
checked and any missing or mismatched tensor is an error too: a checkpoint that does not match is never
a random model.

`build_tiny(root)` writes the `tiny` preset: the real architectures (GroundingDinoForObjectDetection,
Sam2VideoModel, whose folder Sam2Model also loads) built tiny with random weights, saved with
`save_pretrained` (with a small local BERT tokenizer for Grounding DINO), and loaded back by the same
`load_*` functions a real checkpoint takes.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import string
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sam3d.device import resolve_device, resolve_dtype
from sam3d.schemas.fileio import atomic_dir, sha256_file

# Deformable attention has a pure-PyTorch path; never let transformers fetch a kernel from the hub.
os.environ.setdefault("USE_HUB_KERNELS", "0")

DEFAULT_DETECTOR = "IDEA-Research/grounding-dino-base"
DEFAULT_SEGMENTER = "facebook/sam2.1-hiera-large"
TINY_DETECTOR_DIR = "grounding-dino-tiny-random"
TINY_SEGMENTER_DIR = "sam2.1-tiny-random"

WEIGHTS = "model.safetensors"
WEIGHTS_INDEX = "model.safetensors.index.json"
PROCESSOR_FILES = ("preprocessor_config.json", "processor_config.json")
TOKENIZER_FILES = ("tokenizer.json", "vocab.txt")


class ModelLoadError(ValueError):
    """A model folder or hub id that cannot be loaded as asked; the message names the folder and file."""


@dataclass(frozen=True)
class ModelFolder:
    """A checkpoint folder that passed the file checks."""

    model_id: str  # as the user gave it (hub id or path)
    folder: Path
    weight_files: tuple[Path, ...]
    model_type: str

    def weights_sha256(self) -> str:
        """sha256 over the weight files' bytes, in name order (one file: that file's sha256)."""
        digests = [sha256_file(p) for p in self.weight_files]
        if len(digests) == 1:
            return digests[0]
        return hashlib.sha256("".join(digests).encode()).hexdigest()


def _looks_like_hub_id(text: str) -> bool:
    parts = text.split("/")
    return len(parts) == 2 and all(parts) and not text.startswith((".", "~", "/")) and "\\" not in text


def _snapshot(repo_id: str, what: str) -> Path:
    from huggingface_hub import snapshot_download
    from huggingface_hub.errors import HfHubHTTPError, LocalEntryNotFoundError

    try:
        return Path(
            snapshot_download(repo_id, allow_patterns=["*.json", "*.safetensors", "*.txt", "*.model"])
        )
    except LocalEntryNotFoundError as e:
        raise ModelLoadError(
            f"{what} {repo_id!r}: not in the local Hugging Face cache and the hub cannot be reached "
            f"(offline or HF_HUB_OFFLINE=1). On a machine with network run `hf download {repo_id} "
            f"--local-dir DIR` and pass DIR instead (or a local folder written by save_pretrained)."
        ) from e
    except HfHubHTTPError as e:  # unknown or gated repo
        raise ModelLoadError(
            f"{what} {repo_id!r}: the hub refused it ({e}); pass a local folder instead"
        ) from e


def resolve_model_folder(
    path_or_id: str | os.PathLike,
    what: str,
    model_types: tuple[str, ...],
    need_tokenizer: bool = False,
) -> ModelFolder:
    """Check that a folder (or the cached snapshot of a hub id) holds a loadable checkpoint."""
    text = str(path_or_id)
    path = Path(text).expanduser()
    if path.exists():
        folder = path
    elif _looks_like_hub_id(text):
        folder = _snapshot(text, what)
    else:
        raise ModelLoadError(f"{what} {text!r}: no such folder (and not a hub id of the form 'org/name')")
    if not folder.is_dir():
        raise ModelLoadError(
            f"{what} {folder}: not a folder; pass the checkpoint folder (save_pretrained output)"
        )

    def need(name: str, why: str) -> Path:
        p = folder / name
        if not p.is_file():
            raise ModelLoadError(f"{what} {folder}: missing {name} ({why})")
        return p

    config = json.loads(need("config.json", "the model config").read_text())
    model_type = str(config.get("model_type", ""))
    if model_type not in model_types:
        raise ModelLoadError(
            f"{what} {folder}: config.json has model_type {model_type!r}, expected one of {list(model_types)}"
        )
    if (folder / WEIGHTS).is_file():
        weights: tuple[Path, ...] = (folder / WEIGHTS,)
    elif (folder / WEIGHTS_INDEX).is_file():
        shards = sorted(set(json.loads((folder / WEIGHTS_INDEX).read_text()).get("weight_map", {}).values()))
        if not shards:
            raise ModelLoadError(f"{what} {folder}: {WEIGHTS_INDEX} lists no weight files")
        weights = tuple(need(s, f"a weight shard listed in {WEIGHTS_INDEX}") for s in shards)
    else:
        extra = (
            " (only pickled weights found: convert them to safetensors once)"
            if any(folder.glob("*.bin"))
            else ""
        )
        raise ModelLoadError(f"{what} {folder}: missing {WEIGHTS} (the model weights){extra}")
    if not any((folder / f).is_file() for f in PROCESSOR_FILES):
        raise ModelLoadError(f"{what} {folder}: missing {PROCESSOR_FILES[0]} (the image processor config)")
    if need_tokenizer and not any((folder / f).is_file() for f in TOKENIZER_FILES):
        raise ModelLoadError(f"{what} {folder}: missing {TOKENIZER_FILES[0]} (the text tokenizer)")
    return ModelFolder(model_id=text, folder=folder, weight_files=weights, model_type=model_type)


def inference_context(device: str, dtype):
    """`torch.inference_mode()` plus autocast when running in half precision: some ops of these models
    (Grounding DINO's reference points, valid ratios) are computed in float32 whatever the weights, and
    autocast keeps their products in the weights' dtype."""
    import torch

    stack = contextlib.ExitStack()
    stack.enter_context(torch.inference_mode())
    if dtype is not None and dtype != torch.float32:
        stack.enter_context(torch.autocast(device_type=device.split(":")[0], dtype=dtype))
    return stack


@contextlib.contextmanager
def _quiet_transformers() -> Iterator[None]:
    # Sam2Model loading a sam2_video folder warns that the model types differ; that is the documented way
    # the HF SAM2.1 checkpoints serve both classes, so keep it out of the user's log.
    from transformers.utils import logging as hf_logging

    level = hf_logging.get_verbosity()
    hf_logging.set_verbosity_error()
    try:
        yield
    finally:
        hf_logging.set_verbosity(level)


def load_pretrained_strict(cls: Any, folder: ModelFolder, what: str, dtype, device: str):
    """`cls.from_pretrained(folder)` that fails instead of randomly initialising anything."""
    with _quiet_transformers():
        try:
            model, info = cls.from_pretrained(folder.folder, output_loading_info=True, dtype=dtype)
        except (OSError, ValueError, RuntimeError) as e:
            raise ModelLoadError(f"{what} {folder.folder}: {cls.__name__} could not load it: {e}") from e
    missing = sorted(info.get("missing_keys", ()))
    mismatched = sorted(str(m) for m in info.get("mismatched_keys", ()))
    if missing or mismatched:
        shown = ", ".join((missing + mismatched)[:6])
        more = len(missing) + len(mismatched) - 6
        raise ModelLoadError(
            f"{what} {folder.folder}: {folder.weight_files[0].name} does not hold a complete {cls.__name__}: "
            f"{len(missing)} missing and {len(mismatched)} mismatched tensors ({shown}{', ...' if more > 0 else ''})"
        )
    return model.to(device).eval()


def load_detector(
    path_or_id: str | os.PathLike = DEFAULT_DETECTOR,
    *,
    device: str | None = "auto",
    dtype: str | None = "auto",
    batch_size: int = 16,
):
    """A Grounding DINO checkpoint (hub id or folder) -> `GroundingDinoDetector`, loaded once, ready."""
    from transformers import GroundingDinoForObjectDetection, GroundingDinoProcessor

    from sam3d.annotate.grounding.detect import GroundingDinoDetector

    dev = resolve_device(device)  # before touching files: a bad device fails fast
    folder = resolve_model_folder(path_or_id, "detector", ("grounding-dino",), need_tokenizer=True)
    torch_dtype = resolve_dtype(dtype, dev)
    model = load_pretrained_strict(GroundingDinoForObjectDetection, folder, "detector", torch_dtype, dev)
    with _quiet_transformers():
        processor = GroundingDinoProcessor.from_pretrained(folder.folder)
    return GroundingDinoDetector(
        model=model,
        processor=processor,
        model_id=folder.model_id,
        weights_sha256=folder.weights_sha256(),
        device=dev,
        dtype=torch_dtype,
        batch_size=batch_size,
    )


def load_segmenter(
    path_or_id: str | os.PathLike = DEFAULT_SEGMENTER,
    *,
    device: str | None = "auto",
    dtype: str | None = "auto",
    batch_size: int = 16,
):
    """A SAM2.1 checkpoint (hub id or folder) -> `Sam2Segmenter` with the image model (box -> mask) and the
    video model (propagation), both from the same weights file."""
    from transformers import Sam2Model, Sam2Processor, Sam2VideoModel, Sam2VideoProcessor

    from sam3d.annotate.grounding.segment import Sam2Segmenter

    dev = resolve_device(device)  # before touching files: a bad device fails fast
    folder = resolve_model_folder(path_or_id, "segmenter", ("sam2_video", "sam2"))
    torch_dtype = resolve_dtype(dtype, dev)
    image_model = load_pretrained_strict(Sam2Model, folder, "segmenter", torch_dtype, dev)
    video_model = load_pretrained_strict(Sam2VideoModel, folder, "segmenter", torch_dtype, dev)
    with _quiet_transformers():
        image_processor = Sam2Processor.from_pretrained(folder.folder)
        video_processor = Sam2VideoProcessor.from_pretrained(folder.folder)
    return Sam2Segmenter(
        image_model=image_model,
        image_processor=image_processor,
        video_model=video_model,
        video_processor=video_processor,
        model_id=folder.model_id,
        weights_sha256=folder.weights_sha256(),
        device=dev,
        dtype=torch_dtype,
        batch_size=batch_size,
    )


# ---------------------------------------------------------------------------------------------------
# The tiny preset: real classes, tiny configs, random weights.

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
        backbone_config=dict(
            model_type="swin",
            embed_dim=16,
            depths=[1, 1, 1, 1],
            num_heads=[1, 1, 1, 1],
            window_size=4,
            image_size=64,
            out_indices=[2, 3, 4],
            out_features=["stage2", "stage3", "stage4"],
        ),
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
    vision = dict(
        backbone_config=dict(
            model_type="sam2_hiera_det_model",
            hidden_size=16,
            image_size=[image, image],
            blocks_per_stage=[1, 1, 2, 1],
            embed_dim_per_stage=[16, 32, 64, 128],
            num_attention_heads_per_stage=[1, 1, 1, 1],
            window_size_per_stage=[4, 4, 4, 4],
            # A global block must not open a query-pooled stage (window 0 // stride divides by zero).
            global_attention_blocks=[3],
            window_positional_embedding_background_size=[2, 2],
        ),
        backbone_channel_list=[128, 64, 32, 16],
        backbone_feature_sizes=[[image // 4] * 2, [image // 8] * 2, [image // 16] * 2],
        fpn_hidden_size=hidden,
    )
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
        with _quiet_transformers():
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
