"""The default targets are SAM 3D's own view of the object. A SAM 3D-layout `ss_generator.ckpt` with random
weights (RGB and mask branches, both projection nets, idx_emb) is converted with `sam3d teacher convert`,
and every target mode is compared with a reference written here, independently of the project's modules:
SAM 3D's crop (`compute_mask_bbox` + torchvision's crop, pad and Resize), DINOv2 as torch hub defines it
(`dinov2_reference`, plain torch, not the timm class the teacher runs), LayerNorm + SwiGLU
+ idx_emb, and the resample to the student's cells by `grid_sample` at the cells' frame positions."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
import torchvision.transforms as T
import torchvision.transforms.functional as TF
from dinov2_reference import dinov2_patch_tokens, hub_weights
from safetensors.torch import load_file
from typer.testing import CliRunner

from sam3d.annotate.teacher import TargetConfig, load_teacher
from sam3d.cli import app
from sam3d.schemas.grid import is_small_object, token_mask
from sam3d.schemas.manifest import StudentGrid, TokenMaskRule

P = "_base_models.condition_embedder."
MEAN, STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
DIM, HIDDEN, G = 64, 256, 37
HEADS = 2  # the tiny preset's, which the conversion below is held to
GRID = StudentGrid()


def _backbone(seed: int) -> dict:
    """Random DINOv2-reg weights under torch hub's names (a CLS position in pos_embed, register_tokens,
    mask_token), at the real 518 px / 37 x 37 geometry: what SAM 3D's checkpoint nests under `backbone.`."""
    return hub_weights(dim=DIM, depth=2, grid=G, seed=seed)


def _proj(seed: int) -> dict:
    gen = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=gen)  # noqa: E731
    return {
        "0.weight": 1 + 0.1 * r(DIM),
        "0.bias": 0.1 * r(DIM),
        "1.w1.weight": r(HIDDEN, DIM) / DIM**0.5,
        "1.w2.weight": r(DIM, HIDDEN) / HIDDEN**0.5,
        "1.w3.weight": r(HIDDEN, DIM) / DIM**0.5,
    }


@pytest.fixture(scope="module")
def sam3d(tmp_path_factory):
    """(converted teacher folder, the reference parts: image and mask backbones' hub weights, projections,
    idx_emb)."""
    root = tmp_path_factory.mktemp("sam3d_ckpt")
    img, msk = _backbone(1), _backbone(2)
    projs = [_proj(3), _proj(4), _proj(5)]
    idx = torch.randn(3, DIM, generator=torch.Generator().manual_seed(6))
    sd = {}
    for i, backbone in enumerate((img, msk)):
        sd |= {f"{P}module_list.{i}.backbone.{k}": v for k, v in backbone.items()}
    sd[P + "module_list.2.patch_embed.weight"] = torch.randn(8, 3)  # the point map's: not used
    for i, p in enumerate(projs):
        sd |= {f"{P}projection_nets.{i}.{k}": v for k, v in p.items()}
    sd[P + "idx_emb"] = idx
    sd["_base_models.generator.w"] = torch.randn(4, 4)
    torch.save({"state_dict": sd, "epoch": 1}, root / "ss_generator.ckpt")
    res = CliRunner().invoke(
        app,
        [
            "teacher",
            "convert",
            str(root / "ss_generator.ckpt"),
            "--out",
            str(root / "t"),
            "--trust-pickle",
            "--preset",
            "tiny",
        ],
    )
    assert res.exit_code == 0, res.output
    return root / "t", {"image": img, "mask": msk, "proj": projs, "idx": idx}


def _crop_box(mask: np.ndarray, factor=1.2):
    """SAM 3D's `compute_mask_bbox` as upstream writes it."""
    idx = torch.nonzero(torch.from_numpy(mask))
    x0, y0, x1, y1 = (
        idx[:, 1].min().item(),
        idx[:, 0].min().item(),
        idx[:, 1].max().item(),
        idx[:, 0].max().item(),
    )
    cx, cy, size = (x0 + x1) / 2, (y0 + y1) / 2, int(max(x1 - x0, y1 - y0, 2) * factor)
    return int(cx - size // 2), int(cy - size // 2), int(cx + size // 2), int(cy + size // 2)


def _sam3d_input(x: torch.Tensor, box, nearest: bool) -> torch.Tensor:
    """SAM 3D's joint transform on a `C H W` float tensor: crop (zero-padded), pad to a centred square,
    Resize(518), Normalize; the mask resized with nearest and repeated to 3 channels."""
    if box is not None:
        x1, y1, x2, y2 = box
        x = TF.crop(x, y1, x1, y2 - y1, x2 - x1)
    h, w = x.shape[-2:]
    d = abs(h - w)
    x = F.pad(x, (d // 2, d - d // 2, 0, 0) if h > w else (0, 0, d // 2, d - d // 2))
    mode = T.InterpolationMode.NEAREST if nearest else T.InterpolationMode.BILINEAR
    x = T.Resize(518, interpolation=mode)(x)
    if x.shape[0] == 1:
        x = x.expand(3, -1, -1)
    return T.Normalize(MEAN, STD)(x)


def _branch(parts, branch: str, x: torch.Tensor, group: int | None) -> torch.Tensor:
    """DINOv2's patch tokens (CLS and the 4 registers dropped; `dinov2_reference`, not the teacher's timm);
    with a group, LayerNorm + SwiGLU + idx_emb."""
    with torch.no_grad():
        t = dinov2_patch_tokens(parts[branch], x[None], heads=HEADS)[0]
        if group is not None:
            p = parts["proj"][0 if branch == "image" else 1]
            n = F.layer_norm(t, (DIM,), p["0.weight"], p["0.bias"], eps=1e-5)
            t = (F.silu(n @ p["1.w1.weight"].T) * (n @ p["1.w3.weight"].T)) @ p["1.w2.weight"].T
            t = t + parts["idx"][group]
    return t.reshape(G, G, DIM).permute(2, 0, 1)  # D G G


def _to_student(tokens: torch.Tensor, frame_hw, window) -> torch.Tensor:
    """`D G G` teacher grid over `window` (x0, y0, side; frame pixels) -> `256 D` at pi0's cell centres
    (letterbox as lerobot's resize_with_pad), bilinear with clamping (grid_sample, border), unit rows."""
    h, w = frame_hw
    x0, y0, side = window
    ratio = max(w / 224, h / 224)
    rh, rw = int(h / ratio), int(w / ratio)
    centre = (np.arange(16) + 0.5) * 14
    sy = (centre - (224 - rh) // 2) * h / rh
    sx = (centre - (224 - rw) // 2) * w / rw
    cell = side / G
    ty, tx = y0 + (np.arange(G) + 0.5) * cell, x0 + (np.arange(G) + 0.5) * cell
    r, c = np.flatnonzero((ty >= 0) & (ty < h)), np.flatnonzero((tx >= 0) & (tx < w))
    kept = tokens[:, r[0] : r[-1] + 1, c[0] : c[-1] + 1]
    gy = ((sy - ty[r[0]]) / cell + 0.5) / len(r) * 2 - 1
    gx = ((sx - tx[c[0]]) / cell + 0.5) / len(c) * 2 - 1
    grid = torch.from_numpy(np.stack(np.broadcast_arrays(gx[None, :], gy[:, None]), -1)).float()[None]
    out = F.grid_sample(kept[None], grid, mode="bilinear", padding_mode="border", align_corners=False)[0]
    return F.normalize(out.flatten(1).T, dim=-1)


def reference(parts, frame, mask, mode: str, inputs: str, projection: bool) -> torch.Tensor:
    """`256 D_T` targets of one frame, written from SAM 3D's and pi0's definitions."""
    h, w = frame.shape[:2]
    box = _crop_box(mask) if mode == "crop" else None
    if box is None:
        side = max(h, w)
        window = (-(side - w) // 2 if w < h else 0, -((side - h) // 2) if h < w else 0, side)
        window = (-((side - w) // 2), -((side - h) // 2), side)
    else:
        assert box[2] - box[0] == box[3] - box[1], "the test keeps to square boxes"
        window = (box[0], box[1], box[2] - box[0])
    group = (0 if mode == "crop" else 1) if projection else None
    rgb = torch.from_numpy(frame).permute(2, 0, 1).float() / 255.0
    out = _to_student(_branch(parts, "image", _sam3d_input(rgb, box, False), group), (h, w), window)
    if inputs == "image+mask":
        m = torch.from_numpy(mask)[None].float()
        tm = _to_student(_branch(parts, "mask", _sam3d_input(m, box, True), group), (h, w), window)
        out = torch.cat([out, tm], -1) / math.sqrt(2)
    return out


def _frames():
    """A letterboxed 96x128 camera and LIBERO's 256x256, each with an object and a tiny one (3x3 px)."""
    rng = np.random.default_rng(0)
    out = []
    for (h, w), rect in (
        ((96, 128), (30, 40, 60, 76)),
        ((256, 256), (100, 80, 151, 160)),
        ((96, 128), (50, 60, 53, 63)),
    ):
        frame = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
        mask = np.zeros((h, w), bool)
        mask[rect[0] : rect[2], rect[1] : rect[3]] = True
        out.append((frame, mask))
    return out


MODES = [
    ("crop", "image", True),  # the default
    ("crop", "image+mask", True),
    ("crop", "image+mask", False),
    ("full", "image", False),  # the dinov2-full preset
]


@pytest.mark.parametrize("mode,inputs,projection", MODES)
def test_targets_of_each_mode_equal_the_independent_reference(sam3d, mode, inputs, projection):
    folder, parts = sam3d
    teacher = load_teacher(folder)
    data = _frames()
    frames, masks = [f for f, _ in data], [m for _, m in data]
    rule = TokenMaskRule()
    tms = np.stack([token_mask(m, GRID, rule) for m in masks])
    assert is_small_object(masks[2], GRID, rule) and tms[2].sum() >= 1  # the tiny one: the fallback's tokens
    cfg = TargetConfig(input_mode=mode, inputs=inputs, projection=projection, batch_size=2)
    out = teacher.targets(frames, tms, GRID, cfg, masks)
    np.testing.assert_array_equal(out.token_mask, tms)  # every object cell has a target
    for i in range(len(frames)):
        ref = reference(parts, frames[i], masks[i], mode, inputs, projection)[tms[i]]
        assert out.tokens[i].shape == (tms[i].sum(), DIM * (2 if inputs == "image+mask" else 1))
        torch.testing.assert_close(torch.from_numpy(out.tokens[i]), ref, atol=2e-5, rtol=0)
    spec = teacher.spec(cfg)
    assert (spec.input_mode, spec.inputs, spec.projection) == (mode, inputs, projection)
    assert spec.crop_factor == (1.2 if mode == "crop" else None) and spec.dim == out.tokens[0].shape[1]


def test_defaults_are_sam3ds_view_and_the_preset_is_the_old_baseline(sam3d):
    folder, _ = sam3d
    teacher = load_teacher(folder)
    d = teacher.spec(TargetConfig())
    assert (d.input_mode, d.crop_factor, d.inputs, d.projection, d.combine) == (
        "crop",
        1.2,
        "image",
        True,
        None,
    )
    b = teacher.spec(TargetConfig(preset="dinov2-full"))
    assert (b.input_mode, b.inputs, b.projection, b.preset) == ("full", "image", False, "dinov2-full")
    assert teacher.spec(TargetConfig(inputs="image+mask")).combine == "concat"


def test_convert_keeps_both_branches_and_stores_identical_backbones_once(tmp_path, sam3d):
    folder, parts = sam3d
    cfg = json.loads((folder / "teacher.json").read_text())
    assert cfg["mask_branch"] == {"shared_backbone": False, "projection": True}
    keys = set(load_file(str(folder / "teacher.safetensors")))
    assert any(k.startswith("mask_backbone.") for k in keys) and "mask_projection.w1.weight" in keys
    # A checkpoint whose two backbones are bit-identical (SAM 3D freezes both from one DINOv2).
    sd = {}
    for i in (0, 1):
        sd |= {f"{P}module_list.{i}.backbone.{k}": v for k, v in parts["image"].items()}
    for i in (0, 1):
        sd |= {f"{P}projection_nets.{i}.{k}": v for k, v in parts["proj"][i].items()}
    sd[P + "idx_emb"] = parts["idx"]
    torch.save({"state_dict": sd}, tmp_path / "same.ckpt")
    res = CliRunner().invoke(
        app,
        [
            "teacher",
            "convert",
            str(tmp_path / "same.ckpt"),
            "--out",
            str(tmp_path / "s"),
            "--trust-pickle",
            "--preset",
            "tiny",
        ],
    )
    assert res.exit_code == 0 and "backbone shared: bit-identical" in res.output, res.output
    assert json.loads((tmp_path / "s/teacher.json").read_text())["mask_branch"]["shared_backbone"] is True
    shared = load_file(str(tmp_path / "s/teacher.safetensors"))
    assert not any(k.startswith("mask_backbone.") for k in shared)
    assert len(shared) < len(keys)
    # The shared backbone runs the mask branch: the image+mask targets still follow the reference.
    teacher = load_teacher(tmp_path / "s")
    frame, mask = _frames()[0]
    tm = token_mask(mask, GRID, TokenMaskRule())
    out = teacher.targets([frame], tm[None], GRID, TargetConfig(inputs="image+mask"), [mask])
    ref = reference({**parts, "mask": parts["image"]}, frame, mask, "crop", "image+mask", True)[tm]
    torch.testing.assert_close(torch.from_numpy(out.tokens[0]), ref, atol=2e-5, rtol=0)


def _today(teacher, frame, window) -> torch.Tensor:
    """The per-frame host path the teacher used before it ran on its device (kept here as the baseline):
    float frame on the host, canvas, resize, normalise."""
    h, w = frame.shape[:2]
    x = torch.from_numpy(np.ascontiguousarray(frame)).permute(2, 0, 1).float() / 255.0
    canvas = torch.zeros(3, window.side, window.side)
    cx1, cy1, cx2, cy2 = window.content or window.box
    fx1, fy1, fx2, fy2 = max(0, cx1), max(0, cy1), min(w, cx2), min(h, cy2)
    canvas[:, fy1 - window.y0 : fy2 - window.y0, fx1 - window.x0 : fx2 - window.x0] = x[:, fy1:fy2, fx1:fx2]
    size = teacher.arch.img_size
    img = F.interpolate(
        canvas[None], size=(size, size), mode="bilinear", align_corners=False, antialias=window.side > size
    )
    return (img[0] - torch.tensor(MEAN).view(3, 1, 1)) / torch.tensor(STD).view(3, 1, 1)


def test_device_path_equals_the_per_frame_host_path(sam3d, mode="crop"):
    """Issue 16: frames go over once per batch as uint8, crop/resize/normalise, resample and token
    selection run on the device; the targets equal the per-frame host path within 1e-6."""
    from sam3d.annotate.teacher.geometry import resampling
    from sam3d.annotate.teacher.teacher import resample_to_student

    folder, _ = sam3d
    teacher = load_teacher(folder)
    data = _frames()
    frames, masks = [f for f, _ in data], [m for _, m in data]
    tms = np.stack([token_mask(m, GRID, TokenMaskRule()) for m in masks])
    cfg = TargetConfig(input_mode=mode, batch_size=3)
    out = teacher.targets(frames, tms, GRID, cfg, masks)
    for i, (f, m) in enumerate(data):
        win = teacher.window(f.shape[:2], cfg, m)
        old = _today(teacher, f, win)
        np.testing.assert_allclose(teacher.preprocess(f, win).numpy(), old.numpy(), atol=1e-6)
        plan = resampling(f.shape[:2], win, G, GRID)
        dense = resample_to_student([plan], teacher.encode(old[None], teacher.group(cfg)))[0]
        np.testing.assert_allclose(out.tokens[i], dense[torch.from_numpy(tms[i])].numpy(), atol=1e-6)
