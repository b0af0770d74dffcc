"""The teacher's backbone against DINOv2 as SAM 3D loads it (`dinov2_reference`: torch hub's
`dinov2_vitl14_reg` written from facebookresearch/dinov2's definition in plain torch, not with timm, the
class the teacher runs). Random weights under the hub's state-dict names go through the project's own
loading path, as a user's `dinov2_vitl14_reg4_pretrain.pth` would (`convert_checkpoint(source="dinov2")`,
then `load_teacher`), and the teacher's tokens must be the reference's; a reference that misreads the
definition on purpose must not match, so the comparison can fail."""

from __future__ import annotations

import pytest
import torch
from dinov2_reference import MISTAKES, dinov2_patch_tokens, hub_weights, position_embedding

from sam3d.annotate.teacher import convert_checkpoint, load_teacher

DIM, DEPTH, HEADS = 64, 2, 4
# float32 through two blocks: timm's fused attention and the reference's explicit softmax round differently,
# by up to about 1e-6 (measured) on tokens of a few units (the final LayerNorm's scale); 2e-5 leaves a
# margin of about 20x, and every deliberate mistake below moves some token by more than 5e-2.
ATOL = 2e-5
# Small: a 4 x 4 position grid (56 px); real: SAM 3D's 518 px on the trained 37 x 37 grid.
GEOMETRIES = {"small": 4, "real": 37}


def _images(side_rows: int, side_cols: int, n: int = 2, seed: int = 0) -> torch.Tensor:
    return torch.randn(n, 3, side_rows, side_cols, generator=torch.Generator().manual_seed(seed))


@pytest.fixture(scope="module", params=sorted(GEOMETRIES))
def hub_teacher(request, tmp_path_factory):
    """(hub-layout weights, the teacher loaded from them through the project's conversion, grid side)."""
    grid = GEOMETRIES[request.param]
    sd = hub_weights(dim=DIM, depth=DEPTH, grid=grid, seed=1)
    root = tmp_path_factory.mktemp(f"hub_{request.param}")
    torch.save(sd, root / "dinov2_reg4_pretrain.pth")  # the hub's file: a plain pickled state dict
    folder = convert_checkpoint(
        root / "dinov2_reg4_pretrain.pth",
        root / "teacher",
        source="dinov2",
        trust_pickle=True,
        num_heads=HEADS,
    )
    return sd, load_teacher(folder), grid


def test_teacher_tokens_equal_the_dinov2_reference(hub_teacher):
    sd, teacher, grid = hub_teacher
    assert teacher.arch.img_size == grid * 14 and teacher.arch.num_heads == HEADS
    x = _images(grid * 14, grid * 14, n=2 if grid < 10 else 1)
    with torch.inference_mode():
        ours = teacher.encode(x)  # B G G D, CLS and registers dropped
        ref = dinov2_patch_tokens(sd, x, heads=HEADS).reshape(ours.shape)
    assert ref.abs().max() > 0.5  # tokens of unit scale: the tolerance is meaningful
    torch.testing.assert_close(ours, ref, atol=ATOL, rtol=0)


@pytest.mark.parametrize("mistake", [m for m in MISTAKES if m != "legacy-interpolation"])
def test_a_misread_reference_does_not_match(hub_teacher, mistake):
    """Dropping LayerScale, or letting the registers join before the positions are added (so they take the
    CLS position), changes every patch token by far more than the tolerance."""
    sd, teacher, grid = hub_teacher
    x = _images(grid * 14, grid * 14, n=1, seed=2)
    with torch.inference_mode():
        ours = teacher.encode(x).reshape(1, grid * grid, DIM)
        wrong = dinov2_patch_tokens(sd, x, heads=HEADS, mistake=mistake)
        right = dinov2_patch_tokens(sd, x, heads=HEADS)
    torch.testing.assert_close(ours, right, atol=ATOL, rtol=0)
    assert (ours - wrong).abs().max() > 500 * ATOL, mistake


def test_the_trained_grid_uses_the_positions_as_stored():
    """At 518 px the grid is the trained 37 x 37 one and the input square: the hub returns `pos_embed`
    itself, so the teacher (which always runs at the grid its positions were trained at) never
    interpolates. The older scale-factor reading would not be an identity there, were it run."""
    pos = hub_weights(dim=DIM, depth=1, grid=37)["pos_embed"]
    assert position_embedding(pos, 37, 37) is pos
    # What the guard saves: DINOv2's offset 0.1 resamples even an unchanged grid.
    side = pos[:, 1:].reshape(1, 37, 37, DIM).permute(0, 3, 1, 2)
    legacy = torch.nn.functional.interpolate(side, scale_factor=(37.1 / 37, 37.1 / 37), mode="bicubic")
    assert legacy.shape[-2:] == (37, 37) and not torch.allclose(legacy, side, atol=1e-3)


def _hub_to_transformers(sd: dict, depth: int) -> dict:
    """Hub names -> transformers' Dinov2WithRegisters names (the fused qkv split into query, key, value)."""
    e = "embeddings."
    hf = {
        e + "cls_token": sd["cls_token"],
        e + "mask_token": sd["mask_token"],
        e + "register_tokens": sd["register_tokens"],
        e + "position_embeddings": sd["pos_embed"],
        e + "patch_embeddings.projection.weight": sd["patch_embed.proj.weight"],
        e + "patch_embeddings.projection.bias": sd["patch_embed.proj.bias"],
        "layernorm.weight": sd["norm.weight"],
        "layernorm.bias": sd["norm.bias"],
    }
    for i in range(depth):
        h, b = f"encoder.layer.{i}.", f"blocks.{i}."
        for kind in ("weight", "bias"):
            for name, part in zip(
                ("query", "key", "value"), sd[b + "attn.qkv." + kind].chunk(3), strict=True
            ):
                hf[h + f"attention.attention.{name}.{kind}"] = part
            hf[h + "attention.output.dense." + kind] = sd[b + "attn.proj." + kind]
            for n in ("norm1", "norm2", "mlp.fc1", "mlp.fc2"):
                hf[h + f"{n}.{kind}"] = sd[b + f"{n}.{kind}"]
        hf[h + "layer_scale1.lambda1"] = sd[b + "ls1.gamma"]
        hf[h + "layer_scale2.lambda1"] = sd[b + "ls2.gamma"]
    return hf


@pytest.mark.parametrize("rows,cols", [(5, 5), (4, 6), (3, 3)])
def test_position_interpolation_follows_the_hub_off_the_trained_grid(rows, cols):
    """Off the trained grid (larger, non-square, smaller) the reference's interpolation, bicubic to an
    explicit size with antialiasing (the `_reg` models' `interpolate_offset=0.0`), agrees with a second
    implementation of the same model, transformers' Dinov2WithRegisters; DINOv2's older reading (scale
    factor (grid + 0.1) / M, no antialias) does not."""
    from transformers import Dinov2WithRegistersConfig, Dinov2WithRegistersModel

    grid = 4
    sd = hub_weights(dim=DIM, depth=DEPTH, grid=grid, seed=3)
    cfg = Dinov2WithRegistersConfig(
        hidden_size=DIM, num_hidden_layers=DEPTH, num_attention_heads=HEADS, intermediate_size=4 * DIM,
        image_size=grid * 14, patch_size=14, num_register_tokens=4, layerscale_value=1.0,
    )  # fmt: skip
    hf = Dinov2WithRegistersModel(cfg).eval()
    missing, unexpected = hf.load_state_dict(_hub_to_transformers(sd, DEPTH), strict=False)
    assert not unexpected and all(k.startswith("pooler") for k in missing), (missing, unexpected)
    x = _images(rows * 14, cols * 14, n=1, seed=4)
    with torch.inference_mode():
        theirs = hf(pixel_values=x).last_hidden_state[:, 5:]
        ref = dinov2_patch_tokens(sd, x, heads=HEADS)
        legacy = dinov2_patch_tokens(sd, x, heads=HEADS, mistake="legacy-interpolation")
    torch.testing.assert_close(ref, theirs, atol=ATOL, rtol=0)
    assert (legacy - theirs).abs().max() > 50 * ATOL
