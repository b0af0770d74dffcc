"""The teacher's public interface: frames and token masks in, the seed's alignment targets out.

    teacher = load_teacher("teacher/", device="cuda")                 # a folder from `sam3d teacher convert`
    out = teacher.targets(frames, token_masks, StudentGrid(), TargetConfig(input_mode="full"))
    out.tokens[i]          # k_i x D_T float32, unit rows: frame i's object tokens in raster order
    out.token_mask[i]      # L bool: the object cells those rows belong to (the store row's token mask)

Targets follow the seed exactly: the teacher's last-block tokens (SAM 3D's DINOv2 output, optionally
through SAM 3D's projection), the global and register tokens dropped, the 37 x 37 grid resized to the
student's 16 x 16 by bilinear interpolation (geometry in `sam3d.annotate.teacher.geometry`), L2-normalised per
token, object tokens only. Frames are batched whatever camera they come from (every input is resized to
518 px); frames without object tokens never reach the network.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F

from sam3d.annotate.teacher.arch import TeacherModel
from sam3d.annotate.teacher.geometry import Resampling, Window, crop_window, full_window, resampling
from sam3d.annotate.teacher.weights import TeacherError, TeacherInfo, load_teacher_model
from sam3d.schemas.manifest import StudentGrid, TeacherSpec

# DINOv2's (and SAM 3D's `Dino`) input normalisation.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class TeacherInputError(ValueError):
    """Frames, masks or token masks that do not fit together; the message names the frame."""

    exit_code = 2


@dataclass(frozen=True)
class TargetConfig:
    """How targets are made (recorded in the manifest's TeacherSpec and the step's config)."""

    input_mode: Literal["full", "crop"] = "full"
    projection: bool = False  # SAM 3D's learned projection + idx_emb on top of the DINOv2 tokens
    antialias: bool = False  # antialiased bilinear resize from 37 x 37 to 16 x 16
    crop_factor: float = 1.2  # SAM 3D's box_size_factor (crop mode)
    batch_size: int = 16  # images per teacher forward

    def __post_init__(self) -> None:
        if self.input_mode not in ("full", "crop"):
            raise ValueError(f"input_mode must be 'full' or 'crop', got {self.input_mode!r}")
        if self.batch_size < 1:
            raise ValueError("batch_size must be >= 1")


@dataclass(frozen=True)
class TeacherTargets:
    """Targets for `B` camera frames."""

    tokens: list[np.ndarray]  # B arrays of k_i x D_T float32, unit rows, raster order of token_mask[i]
    token_mask: np.ndarray  # B L bool: object cells with a target (input mask restricted to `valid`)
    valid: np.ndarray  # B L bool: cells the teacher's window covers (computed for frames with objects only)
    windows: list[Window | None]  # what the teacher saw per frame (None: no object token, not run)


class Teacher:
    """A loaded teacher on a device. `dtype` bfloat16 runs the network under autocast (the default on
    GPU); float32 everywhere else. Outputs are deterministic for a given input, weights, device, dtype and
    batch size (no sampling, no dropout; eval mode)."""

    def __init__(
        self,
        model: TeacherModel,
        info: TeacherInfo,
        weights_sha256: str,
        device: str | torch.device = "cpu",
        dtype: str | None = None,
    ):
        self.device = torch.device(device)
        if dtype is None:
            dtype = "bfloat16" if self.device.type == "cuda" else "float32"
        if dtype not in ("float32", "bfloat16"):
            raise ValueError(f"teacher dtype must be float32 or bfloat16, got {dtype!r}")
        self.dtype = dtype
        self.model = model.to(self.device).eval()
        self.info = info
        self.weights_sha256 = weights_sha256
        self._mean = torch.tensor(IMAGENET_MEAN, device=self.device).view(3, 1, 1)
        self._std = torch.tensor(IMAGENET_STD, device=self.device).view(3, 1, 1)

    @property
    def arch(self):
        return self.info.arch

    @property
    def dim(self) -> int:
        return self.info.arch.embed_dim

    @property
    def has_projection(self) -> bool:
        return self.info.projection is not None

    def spec(self, config: TargetConfig) -> TeacherSpec:
        """The manifest's record of this teacher under `config`."""
        return TeacherSpec(
            name=self.info.name,
            weights_sha256=self.weights_sha256,
            block=self.arch.depth,
            input_size=self.arch.img_size,
            dim=self.dim,
            patch_grid=self.arch.grid,
            input_mode=config.input_mode,
            projection=config.projection,
            resample="bilinear",
            antialias=config.antialias,
        )

    # -- the network -----------------------------------------------------------------------------------

    def preprocess(self, frame: np.ndarray, window: Window) -> torch.Tensor:
        """`H W 3` uint8 RGB -> `3 S S` normalised float, as SAM 3D feeds its DINOv2: the window cut out
        (zeros outside the frame and outside `window.content`), bilinear resize with antialias (torchvision's
        `Resize(518)` on tensors), ImageNet normalisation."""
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise TeacherInputError(f"frames must be H x W x 3 uint8 RGB, got {frame.shape} {frame.dtype}")
        h, w = frame.shape[:2]
        x = torch.from_numpy(np.ascontiguousarray(frame)).to(self.device).permute(2, 0, 1).float() / 255.0
        canvas = torch.zeros(3, window.side, window.side, device=self.device)
        cx1, cy1, cx2, cy2 = window.content or window.box
        fx1, fy1, fx2, fy2 = max(0, cx1), max(0, cy1), min(w, cx2), min(h, cy2)
        if fx2 > fx1 and fy2 > fy1:
            canvas[:, fy1 - window.y0 : fy2 - window.y0, fx1 - window.x0 : fx2 - window.x0] = x[
                :, fy1:fy2, fx1:fx2
            ]
        size = self.arch.img_size
        # Antialiasing only changes a downscale; upscaling with it gives plain bilinear weights, slower.
        img = F.interpolate(
            canvas[None],
            size=(size, size),
            mode="bilinear",
            align_corners=False,
            antialias=window.side > size,
        )[0]
        return (img - self._mean) / self._std

    @torch.inference_mode()
    def encode(self, images: torch.Tensor, group: int | None = None) -> torch.Tensor:
        """`B 3 S S` preprocessed images -> `B G G D` float32 patch tokens (CLS and registers dropped); with
        `group`, through SAM 3D's projection and `idx_emb[group]`."""
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.dtype == "bfloat16"):
            tokens = self.model(images.to(self.device), group)
        g = self.arch.grid
        return tokens.float().reshape(images.shape[0], g, g, self.dim)

    def group(self, config: TargetConfig) -> int | None:
        if not config.projection:
            return None
        if self.info.projection is None:
            raise TeacherError(f"teacher {self.info.name} has no SAM 3D projection; run with projection off")
        p = self.info.projection
        return p.group_crop if config.input_mode == "crop" else p.group_full

    # -- targets ---------------------------------------------------------------------------------------

    def window(self, frame_shape: tuple[int, int], config: TargetConfig, mask: np.ndarray | None) -> Window:
        if config.input_mode == "full":
            return full_window(*frame_shape)
        if mask is None:
            raise TeacherInputError(
                "crop mode needs the object's pixel mask for every frame with object tokens"
            )
        if mask.shape != tuple(frame_shape):
            raise TeacherInputError(f"mask is {mask.shape}, frame is {tuple(frame_shape)}")
        return crop_window(mask, config.crop_factor)

    def student_tokens(
        self,
        frames: Sequence[np.ndarray],
        grid: StudentGrid,
        config: TargetConfig,
        masks: Sequence[np.ndarray | None] | None = None,
        names: Sequence[str] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, list[Window]]:
        """Dense targets for every frame: (`B L D` float32 unit tokens, `B L` bool valid, windows). Cells
        outside `valid` hold whatever the clamped resampling gives; they carry no target."""
        windows, plans = [], []
        for i, frame in enumerate(frames):
            try:
                win = self.window(frame.shape[:2], config, None if masks is None else masks[i])
            except (TeacherInputError, ValueError) as e:
                raise TeacherInputError(f"{names[i] if names else f'frame {i}'}: {e}") from e
            windows.append(win)
            plans.append(resampling(frame.shape[:2], win, self.arch.grid, grid, config.antialias))
        group = self.group(config)
        out, valid = [], []
        for s in range(0, len(frames), config.batch_size):
            idx = range(s, min(s + config.batch_size, len(frames)))
            images = torch.stack([self.preprocess(frames[i], windows[i]) for i in idx])
            tokens = self.encode(images, group)  # n G G D
            out.append(resample_to_student([plans[i] for i in idx], tokens))
            valid.extend(plans[i].valid for i in idx)
        dense = (
            torch.cat(out) if out else torch.zeros(0, grid.tokens_per_camera, self.dim, device=self.device)
        )
        return (
            dense,
            torch.from_numpy(np.stack(valid) if valid else np.zeros((0, grid.tokens_per_camera), bool)),
            windows,
        )

    def targets(
        self,
        frames: Sequence[np.ndarray],
        token_masks: np.ndarray,
        grid: StudentGrid,
        config: TargetConfig,
        masks: Sequence[np.ndarray | None] | None = None,
        names: Sequence[str] | None = None,
    ) -> TeacherTargets:
        """Object-token targets for `B` camera frames (any mix of cameras and sizes).

        frames: B arrays `H W 3` uint8 RGB, in the dataset's stored orientation.
        token_masks: `B L` bool on the student grid (`sam3d.schemas.grid.token_mask`), raster order.
        masks: B pixel masks `H W` bool (crop mode; None entries allowed where the token mask is empty).
        In full mode the output token mask equals the input; in crop mode object cells whose centre falls
        outside the crop window are dropped from it. `names` label the frames in error messages."""
        b, n_tok = len(frames), grid.tokens_per_camera
        token_masks = np.asarray(token_masks, dtype=bool)
        if token_masks.shape != (b, n_tok):
            raise TeacherInputError(f"token_masks has shape {token_masks.shape}, expected ({b}, {n_tok})")
        if names is not None and len(names) != b:
            raise TeacherInputError(f"{len(names)} names for {b} frames")
        if masks is not None and len(masks) != b:
            raise TeacherInputError(f"{len(masks)} masks for {b} frames")
        need = [i for i in range(b) if token_masks[i].any()]
        out_mask = np.zeros((b, n_tok), bool)
        out_valid = np.zeros((b, n_tok), bool)
        all_windows: list[Window | None] = [None] * b
        tokens = [np.zeros((0, self.dim), np.float32) for _ in range(b)]
        # One batch at a time, so only `batch_size` dense grids are ever held.
        for s in range(0, len(need), config.batch_size):
            chunk = need[s : s + config.batch_size]
            label = [names[i] if names else f"frame {i}" for i in chunk]
            dense, valid, windows = self.student_tokens(
                [frames[i] for i in chunk],
                grid,
                config,
                None if masks is None else [masks[i] for i in chunk],
                label,
            )
            dense_np, valid_np = dense.cpu().numpy(), valid.numpy()
            for j, i in enumerate(chunk):
                outside = token_masks[i] & ~valid_np[j]
                if outside.any() and config.input_mode == "full":
                    raise TeacherInputError(
                        f"{label[j]}: the token mask marks {int(outside.sum())} cells that show no image (letterbox "
                        "padding); token masks must come from sam3d.schemas.grid.token_mask on this frame's size"
                    )
                m = token_masks[i] & valid_np[j]
                out_mask[i], out_valid[i], all_windows[i] = m, valid_np[j], windows[j]
                tokens[i] = np.ascontiguousarray(dense_np[j][m])
        return TeacherTargets(tokens=tokens, token_mask=out_mask, valid=out_valid, windows=all_windows)


def resample_to_student(
    plans: Sequence[Resampling], tokens: torch.Tensor, normalize: bool = True
) -> torch.Tensor:
    """`n G G D` teacher grids -> `n L D` student-grid tokens through each frame's resampling matrices (the
    separable bilinear resize), L2-normalised per token unless `normalize` is False."""
    rows = torch.from_numpy(np.stack([p.rows for p in plans])).to(tokens.device)  # n h G
    cols = torch.from_numpy(np.stack([p.cols for p in plans])).to(tokens.device)  # n w G
    x = torch.einsum("nyi,nijd->nyjd", rows, tokens.float())
    x = torch.einsum("nxj,nyjd->nyxd", cols, x)
    x = x.reshape(len(plans), rows.shape[1] * cols.shape[1], tokens.shape[-1])
    return F.normalize(x, dim=-1) if normalize else x


def load_teacher(path: str | Path, device: str | torch.device = "cpu", dtype: str | None = None) -> Teacher:
    """A teacher from a folder (`sam3d teacher convert` / `init`) or a timm DINOv2-reg `.safetensors` file.
    `dtype` None: bfloat16 autocast on CUDA, float32 elsewhere."""
    model, info, sha = load_teacher_model(path)
    return Teacher(model, info, sha, device=device, dtype=dtype)
