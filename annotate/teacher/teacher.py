"""The teacher's public interface: frames and token masks in, the seed's alignment targets out.

    teacher = load_teacher("teacher/", device="cuda")                 # a folder from `sam3d teacher convert`
    out = teacher.targets(frames, token_masks, StudentGrid(), TargetConfig(), masks)
    out.tokens[i]          # k_i x D_T float32, unit rows: frame i's object tokens in raster order
    out.token_mask[i]      # L bool: the object cells those rows belong to (the store row's token mask)

By default (`TargetConfig()`, preset `sam3d`) the teacher sees what SAM 3D's generator sees of the object:
the image cropped around its mask as SAM 3D crops it (`crop_around_mask_with_padding`, the mask box x 1.2,
square, zero-padded, resized to 518), through the RGB branch's DINOv2 and SAM 3D's learned projection
(`projection_nets.0`, `idx_emb[cropped]`). `inputs="image+mask"` adds the mask branch (`module_list.1` on the
binary mask crop, `projection_nets.1`), combined per token by concatenation. The global and register
tokens are dropped, the 37 x 37 grid is resampled onto the student's cells (geometry in
`sam3d.annotate.teacher.geometry`), L2-normalised per token, object tokens only. Preset `dinov2-full` is the
full-frame DINOv2 baseline (the targets of format-1.0 stores). `TargetConfig` and the presets are in
`config.py`.

On the model's device: the batch's frames (and masks) go over once, as uint8; the crop, resize and
normalisation, the network, the resampling and the token selection run there, and only the object tokens
come back. Frames without object tokens never reach the network.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from sam3d.annotate.teacher.arch import TeacherModel
from sam3d.annotate.teacher.config import TargetConfig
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
class TeacherTargets:
    """Targets for `B` camera frames."""

    tokens: list[np.ndarray]  # B arrays of k_i x D_T float32, unit rows, raster order of token_mask[i]
    token_mask: np.ndarray  # B L bool: object cells with a target (the input token mask)
    valid: np.ndarray  # B L bool: cells that get a target (image cells; computed for frames with objects)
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
        self._mean = torch.tensor(IMAGENET_MEAN, device=self.device).view(1, 3, 1, 1)
        self._std = torch.tensor(IMAGENET_STD, device=self.device).view(1, 3, 1, 1)

    @property
    def arch(self):
        return self.info.arch

    @property
    def dim(self) -> int:
        """The backbone's token width."""
        return self.info.arch.embed_dim

    def target_dim(self, config: TargetConfig) -> int:
        """D_T of the stored targets: the width, twice it for image+mask (concatenated)."""
        return self.dim * (2 if config.inputs == "image+mask" else 1)

    @property
    def has_projection(self) -> bool:
        return self.info.projection is not None

    def parts(self) -> dict[str, bool]:
        """Which SAM 3D parts this teacher holds (what `sam3d teacher info` prints)."""
        m = self.info.mask
        return {
            "image_backbone": True,
            "image_projection": self.info.projection is not None,
            "idx_emb": self.info.projection is not None,
            "mask_backbone": m is not None,
            "mask_projection": m is not None and m.projection,
        }

    def check(self, config: TargetConfig) -> None:
        """Refuse a config this teacher cannot serve, naming what is missing."""
        if config.projection and self.info.projection is None:
            raise TeacherError(
                f"teacher {self.info.name} has no SAM 3D projection; run with projection off "
                "(--no-teacher-projection, or --teacher-preset dinov2-full)"
            )
        if config.inputs == "image+mask":
            m = self.info.mask
            if m is None:
                raise TeacherError(
                    f"teacher {self.info.name} has no SAM 3D mask branch (module_list.1); use inputs "
                    "'image', or convert SAM 3D's checkpoint with its mask branch"
                )
            if config.projection and not m.projection:
                raise TeacherError(f"teacher {self.info.name} has no projection for its mask branch")

    def spec(self, config: TargetConfig) -> TeacherSpec:
        """The manifest's record of this teacher under `config`."""
        self.check(config)
        return TeacherSpec(
            name=self.info.name,
            weights_sha256=self.weights_sha256,
            block=self.arch.depth,
            input_size=self.arch.img_size,
            dim=self.target_dim(config),
            patch_grid=self.arch.grid,
            input_mode=config.input_mode,
            crop_factor=config.crop_factor if config.input_mode == "crop" else None,
            inputs=config.inputs,
            combine="concat" if config.inputs == "image+mask" else None,
            projection=config.projection,
            preset=config.preset,
            resample="bilinear",
            antialias=config.antialias,
        )

    # -- the network -----------------------------------------------------------------------------------

    def upload(
        self, frames: Sequence[np.ndarray], masks: Sequence[np.ndarray | None] | None = None
    ) -> torch.Tensor:
        """The batch on the device in one transfer: `B Hmax Wmax C` uint8 (RGB, plus the mask as a 4th
        channel of 0/1 when `masks` is given), frames of different sizes zero-padded at the bottom/right."""
        for f in frames:
            if f.ndim != 3 or f.shape[2] != 3 or f.dtype != np.uint8:
                raise TeacherInputError(f"frames must be H x W x 3 uint8 RGB, got {f.shape} {f.dtype}")
        hm = max(f.shape[0] for f in frames)
        wm = max(f.shape[1] for f in frames)
        c = 3 if masks is None else 4
        host = np.zeros((len(frames), hm, wm, c), np.uint8)
        for i, f in enumerate(frames):
            host[i, : f.shape[0], : f.shape[1], :3] = f
            if masks is not None and masks[i] is not None:
                host[i, : f.shape[0], : f.shape[1], 3] = np.asarray(masks[i], bool)
        return torch.from_numpy(host).to(self.device, non_blocking=True)

    def preprocess_batch(
        self, batch: torch.Tensor, shapes: Sequence[tuple[int, int]], windows: Sequence[Window]
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """On the device: uint8 `B H W C` -> (`B 3 S S` normalised images, `B 3 S S` normalised masks or
        None), as SAM 3D feeds its DINOv2: the window cut out (zeros outside the frame and outside
        `window.content`), the image resized bilinearly with antialias (torchvision's `Resize(518)` on
        tensors), the mask with nearest (SAM 3D resizes masks with nearest), a 1-channel mask repeated to 3
        channels, ImageNet normalisation of both."""
        size = self.arch.img_size
        with_mask = batch.shape[-1] == 4
        # Normalised straight into the batch tensors, frame by frame: one allocation per batch, no
        # `torch.cat` copy and no whole-batch temporaries (the same float32 operations, so the same bits).
        n = len(windows)
        img = torch.empty(n, 3, size, size, device=self.device)
        msk = torch.empty(n, 3, size, size, device=self.device) if with_mask else None
        for i, win in enumerate(windows):
            h, w = shapes[i]
            x = batch[i, :h, :w].permute(2, 0, 1)  # C H W uint8
            canvas = torch.zeros(x.shape[0], win.side, win.side, dtype=torch.uint8, device=self.device)
            cx1, cy1, cx2, cy2 = win.content or win.box
            fx1, fy1, fx2, fy2 = max(0, cx1), max(0, cy1), min(w, cx2), min(h, cy2)
            if fx2 > fx1 and fy2 > fy1:
                canvas[:, fy1 - win.y0 : fy2 - win.y0, fx1 - win.x0 : fx2 - win.x0] = x[:, fy1:fy2, fx1:fx2]
            rgb = canvas[None, :3].float() / 255.0
            # Antialiasing only changes a downscale; upscaling with it gives plain bilinear weights, slower.
            resized = F.interpolate(
                rgb, size=(size, size), mode="bilinear", align_corners=False, antialias=win.side > size
            )
            torch.sub(resized, self._mean, out=img[i : i + 1]).div_(self._std)
            if with_mask:
                m = F.interpolate(canvas[None, 3:].float(), size=(size, size), mode="nearest")
                torch.sub(m.expand(-1, 3, -1, -1), self._mean, out=msk[i : i + 1]).div_(self._std)
        return img, msk

    def preprocess(self, frame: np.ndarray, window: Window) -> torch.Tensor:
        """One frame -> `3 S S` normalised image (`preprocess_batch` of a batch of one)."""
        return self.preprocess_batch(self.upload([frame]), [frame.shape[:2]], [window])[0][0]

    @torch.inference_mode()
    def encode(self, images: torch.Tensor, group: int | None = None, branch: str = "image") -> torch.Tensor:
        """`B 3 S S` preprocessed images -> `B G G D` float32 patch tokens (CLS and registers dropped); with
        `group`, through that branch's SAM 3D projection and `idx_emb[group]`."""
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.dtype == "bfloat16"):
            tokens = self.model(images.to(self.device), group, branch)
        g = self.arch.grid
        return tokens.float().reshape(images.shape[0], g, g, self.dim)

    def group(self, config: TargetConfig) -> int | None:
        if not config.projection:
            return None
        self.check(config)
        p = self.info.projection
        return p.group_crop if config.input_mode == "crop" else p.group_full

    # -- targets ---------------------------------------------------------------------------------------

    def window(self, frame_shape: tuple[int, int], config: TargetConfig, mask: np.ndarray | None) -> Window:
        if config.needs_masks:
            if mask is None:
                what = "crop mode" if config.input_mode == "crop" else "inputs image+mask"
                raise TeacherInputError(
                    f"{what} needs the object's pixel mask for every frame with object tokens"
                )
            if mask.shape != tuple(frame_shape):
                raise TeacherInputError(f"mask is {mask.shape}, frame is {tuple(frame_shape)}")
        if config.input_mode == "full":
            return full_window(*frame_shape)
        return crop_window(mask, config.crop_factor)

    def student_tokens(
        self,
        frames: Sequence[np.ndarray],
        grid: StudentGrid,
        config: TargetConfig,
        masks: Sequence[np.ndarray | None] | None = None,
        names: Sequence[str] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, list[Window]]:
        """Dense targets for every frame, on the device: (`B L D_T` float32 unit tokens, `B L` bool valid,
        windows). Cells outside `valid` (letterbox padding) hold whatever the clamped resampling gives; they
        carry no target."""
        self.check(config)
        windows, plans = [], []
        for i, frame in enumerate(frames):
            try:
                win = self.window(frame.shape[:2], config, None if masks is None else masks[i])
            except (TeacherInputError, ValueError) as e:
                raise TeacherInputError(f"{names[i] if names else f'frame {i}'}: {e}") from e
            windows.append(win)
            plans.append(resampling(frame.shape[:2], win, self.arch.grid, grid, config.antialias))
        group = self.group(config)
        use_mask = config.inputs == "image+mask"
        out, valid = [], []
        for s in range(0, len(frames), config.batch_size):
            idx = list(range(s, min(s + config.batch_size, len(frames))))
            batch = self.upload([frames[i] for i in idx], [masks[i] for i in idx] if use_mask else None)
            images, mask_images = self.preprocess_batch(
                batch, [frames[i].shape[:2] for i in idx], [windows[i] for i in idx]
            )
            chunk = [plans[i] for i in idx]
            dense = resample_to_student(chunk, self.encode(images, group))  # n L D, unit rows
            if use_mask:
                dense_m = resample_to_student(chunk, self.encode(mask_images, group, "mask"))
                dense = torch.cat([dense, dense_m], dim=-1) / math.sqrt(2.0)
            out.append(dense)
            valid.extend(plans[i].valid for i in idx)
        d = self.target_dim(config)
        dense = torch.cat(out) if out else torch.zeros(0, grid.tokens_per_camera, d, device=self.device)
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
        masks: B pixel masks `H W` bool (crop mode or image+mask; None entries allowed where the token mask
        is empty). The output token mask equals the input: every object cell gets a target (in crop mode a
        cell whose centre lies outside the crop takes the crop's nearest tokens, as `interpolate` clamps).
        `names` label the frames in error messages."""
        b, n_tok = len(frames), grid.tokens_per_camera
        token_masks = np.asarray(token_masks, dtype=bool)
        if token_masks.shape != (b, n_tok):
            raise TeacherInputError(f"token_masks has shape {token_masks.shape}, expected ({b}, {n_tok})")
        if names is not None and len(names) != b:
            raise TeacherInputError(f"{len(names)} names for {b} frames")
        if masks is not None and len(masks) != b:
            raise TeacherInputError(f"{len(masks)} masks for {b} frames")
        self.check(config)
        need = [i for i in range(b) if token_masks[i].any()]
        out_mask = np.zeros((b, n_tok), bool)
        out_valid = np.zeros((b, n_tok), bool)
        all_windows: list[Window | None] = [None] * b
        d = self.target_dim(config)
        tokens = [np.zeros((0, d), np.float32) for _ in range(b)]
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
            valid_np = valid.numpy()
            for j, i in enumerate(chunk):
                outside = token_masks[i] & ~valid_np[j]
                if outside.any():
                    raise TeacherInputError(
                        f"{label[j]}: the token mask marks {int(outside.sum())} cells that show no image (letterbox "
                        "padding); token masks must come from sam3d.schemas.grid.token_mask on this frame's size"
                    )
            # Token selection on the device: only the object tokens come back to the host.
            sel = torch.from_numpy(token_masks[chunk]).to(dense.device)
            picked = dense[sel].cpu().numpy()
            counts = token_masks[chunk].sum(1)
            offsets = np.concatenate([[0], np.cumsum(counts)])
            for j, i in enumerate(chunk):
                out_mask[i], out_valid[i], all_windows[i] = token_masks[i], valid_np[j], windows[j]
                tokens[i] = np.ascontiguousarray(picked[offsets[j] : offsets[j + 1]])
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
