"""Contact sheets: a few keyframes of one camera tiled into one image, each with its time burned in, so
a vision-language model sees the whole episode in one picture and can say when each subtask happens.

One sheet per camera; the keyframes are evenly spaced over the episode, first and last frame included.
Their digest (the sampled pixels, indices and camera names) keys the VLM's answer cache.
"""

from __future__ import annotations

import base64
import hashlib
import io
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sam3d.errors import UserError


class FramesError(UserError, ValueError):
    """The episode given to a decomposer that looks at frames has none to show."""


@dataclass(frozen=True)
class SheetConfig:
    keyframes: int = 8  # frames per camera sheet
    columns: int = 4
    tile_width: int = 256  # pixels; the height follows the camera's aspect ratio

    def describe(self) -> dict[str, int]:
        return {"keyframes": self.keyframes, "columns": self.columns, "tile_width": self.tile_width}


@dataclass(frozen=True)
class Keyframes:
    """The frames a VLM is shown: per camera, `(K, H, W, 3)` uint8 at `indices` (episode frames)."""

    indices: tuple[int, ...]
    frames: dict[str, np.ndarray]
    fps: float
    length: int

    def times(self) -> list[float]:
        return [i / self.fps for i in self.indices]

    def digest(self) -> str:
        h = hashlib.sha256(f"{self.length}:{self.fps}:{list(self.indices)}".encode())
        for cam in sorted(self.frames):
            arr = np.ascontiguousarray(self.frames[cam])
            h.update(f"\0{cam}:{arr.shape}\0".encode())
            h.update(arr.tobytes())
        return h.hexdigest()


def keyframe_indices(length: int, k: int) -> list[int]:
    """`k` evenly spaced frame indices over `length` frames, first and last included (fewer if short)."""
    if length <= 0:
        return []
    if length <= k:
        return list(range(length))
    return sorted({round(i * (length - 1) / (k - 1)) for i in range(k)})


def episode_keyframes(episode: Any, config: SheetConfig = SheetConfig()) -> Keyframes:
    """The keyframes of an episode: an `EpisodeWork` (frames decoded already: `frames` is a mapping) or
    an ingest `Episode` (decoded here, only the keyframes)."""
    if episode is None:
        raise FramesError("a decomposer that looks at the frames needs the episode's frames (none given)")
    inner = getattr(episode, "episode", episode)  # EpisodeWork -> its ingest Episode
    fps = float(getattr(inner, "fps", 0) or 0) or 30.0
    frames = getattr(episode, "frames", None)
    if isinstance(frames, Mapping) and frames:
        cams: Sequence[str] = tuple(getattr(episode, "cameras", None) or frames)
        length = int(next(iter(frames.values())).shape[0])
        idx = keyframe_indices(length, config.keyframes)
        return Keyframes(tuple(idx), {c: np.asarray(frames[c])[idx] for c in cams}, fps, length)
    if hasattr(inner, "frame_sets") and getattr(inner, "camera_keys", None):
        length = int(inner.length)
        idx = keyframe_indices(length, config.keyframes)
        sets = list(inner.frame_sets(idx))
        cams = tuple(inner.camera_keys)
        return Keyframes(tuple(idx), {c: np.stack([s[c] for s in sets]) for c in cams}, fps, length)
    raise FramesError(
        f"episode {getattr(episode, 'episode_index', '?')}: no camera frames to show a vision-language model"
    )


def _font(size: int):
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1: the bitmap font only
        return ImageFont.load_default()


def contact_sheet(
    frames: np.ndarray, times: Sequence[float], camera: str, config: SheetConfig = SheetConfig()
):
    """One PIL image: the frames tiled `config.columns` across, each labelled with its time ("t=1.50s"),
    and the camera's name above."""
    from PIL import Image, ImageDraw

    n, h, w = frames.shape[:3]
    tw = config.tile_width
    th = max(1, round(h * tw / w))
    cols = min(config.columns, n)
    rows = -(-n // cols)
    header = 20
    sheet = Image.new("RGB", (cols * tw, header + rows * th), (0, 0, 0))
    draw = ImageDraw.Draw(sheet)
    font = _font(14)
    draw.text((4, 2), camera, fill=(255, 255, 255), font=font)
    for i in range(n):
        tile = Image.fromarray(np.asarray(frames[i], dtype=np.uint8)).resize((tw, th))
        x, y = (i % cols) * tw, header + (i // cols) * th
        sheet.paste(tile, (x, y))
        label = f"t={times[i]:.2f}s"
        box = draw.textbbox((x + 3, y + 3), label, font=font)
        draw.rectangle((box[0] - 2, box[1] - 2, box[2] + 2, box[3] + 2), fill=(0, 0, 0))
        draw.text((x + 3, y + 3), label, fill=(255, 255, 0), font=font)
    return sheet


def sheets(keyframes: Keyframes, config: SheetConfig = SheetConfig()) -> dict[str, Any]:
    """camera -> its contact sheet (PIL image)."""
    times = keyframes.times()
    return {cam: contact_sheet(arr, times, cam, config) for cam, arr in keyframes.frames.items()}


def png_data_url(image) -> str:
    """A `data:image/png;base64,...` URL of a PIL image (an OpenAI `image_url` content part)."""
    buf = io.BytesIO()
    image.save(buf, format="PNG", optimize=False)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def decode_data_url(url: str):
    """The PIL image of a base64 `data:image/...` URL (what a local VLM is given)."""
    from PIL import Image

    if not url.startswith("data:image/") or ";base64," not in url:
        raise ValueError(f"not a base64 image data URL: {url[:40]!r}")
    return Image.open(io.BytesIO(base64.b64decode(url.split(";base64,", 1)[1]))).convert("RGB")
