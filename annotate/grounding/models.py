"""Loading the grounding models, one path for hub ids and local folders, and what their wrappers share.

`detect.load_detector(path_or_id)` / `segment.load_segmenter(path_or_id)` take a local folder (a `save_pretrained` /
`huggingface-cli download` copy) or a hub repo id. A hub id is resolved to its snapshot folder in the
local Hugging Face cache (downloaded first when the hub is reachable), and from there both go through
the same checks: the folder must hold `config.json`, safetensors weights (every shard an index names),
the processor config and, for Grounding DINO, the tokenizer; each missing file is named in the error.
`from_pretrained` would fill missing weights with random values and only warn, so the loading info is
checked and any missing or mismatched tensor is an error too: a checkpoint that does not match is never
a random model. The `tiny` preset (`tiny.build_tiny`) goes through the same loaders.

This module imports neither wrapper: `detect` and `segment` import it.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Self

from sam3d.device import resolve_device, resolve_dtype
from sam3d.errors import UserError
from sam3d.schemas.fileio import sha256_bytes, sha256_file

# Deformable attention has a pure-PyTorch path; never let transformers fetch a kernel from the hub.
os.environ.setdefault("USE_HUB_KERNELS", "0")

WEIGHTS = "model.safetensors"
WEIGHTS_INDEX = "model.safetensors.index.json"
PROCESSOR_FILES = ("preprocessor_config.json", "processor_config.json")
TOKENIZER_FILES = ("tokenizer.json", "vocab.txt")


class ModelLoadError(UserError, ValueError):
    """A model folder or hub id that cannot be loaded as asked; the message names the folder and file."""


@dataclass
class CallStats:
    """Model invocations: `frames` counts every frame passed (a batch of n counts n), `batches` the
    forward passes, `seconds` the wall time spent in them (pre/post-processing included)."""

    frames: int = 0
    batches: int = 0
    seconds: float = 0.0

    def add(self, frames: int, seconds: float) -> None:
        self.frames += frames
        self.batches += 1
        self.seconds += seconds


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
        return sha256_bytes("".join(digests).encode())


@dataclass(kw_only=True)
class LoadedModel:
    """What every loaded model wrapper (`detect.GroundingDinoDetector`, `segment.Sam2Segmenter`) holds
    besides its models and processors: where the weights came from and how they run."""

    model_id: str  # as the user gave it (hub id or path)
    weights_sha256: str  # `ModelFolder.weights_sha256`
    device: str = "cpu"
    dtype: Any = None  # the torch dtype of the weights; None: float32
    batch_size: int = 16  # frames per forward pass

    @classmethod
    def from_folder(cls, folder: ModelFolder, device: str, dtype, batch_size: int, **models: Any) -> Self:
        """The wrapper of `models` loaded from `folder`, on `open_checkpoint`'s device and dtype."""
        return cls(
            **models,
            model_id=folder.model_id,
            weights_sha256=folder.weights_sha256(),
            device=device,
            dtype=dtype,
            batch_size=batch_size,
        )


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
def quiet_transformers() -> Iterator[None]:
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
    with quiet_transformers():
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


def open_checkpoint(
    path_or_id: str | os.PathLike,
    what: str,
    model_types: tuple[str, ...],
    device: str | None,
    dtype: str | None,
    need_tokenizer: bool = False,
) -> tuple[ModelFolder, str, Any]:
    """(checked folder, resolved device, torch dtype) of a checkpoint to load. The device is resolved
    before any file is touched: a bad device fails fast."""
    dev = resolve_device(device)
    folder = resolve_model_folder(path_or_id, what, model_types, need_tokenizer=need_tokenizer)
    return folder, dev, resolve_dtype(dtype, dev)
