"""Conversion of SAM 3D's checkpoint and strict loading. The checkpoints are made here from tiny random
models, laid out exactly like SAM 3D's `ss_generator.ckpt` (a Lightning pickle: `state_dict` with the
condition embedder under `_base_models.condition_embedder.`, hub DINOv2 names, `projection_nets`,
`idx_emb`, next to the generator's own weights and pickled hyper-parameters)."""

from __future__ import annotations

import argparse
import hashlib

import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

from sam3d.annotate.teacher import PRESETS, TeacherError, TeacherModel, convert_checkpoint, load_teacher
from sam3d.annotate.teacher.arch import ProjectionArch, ViTArch, build_backbone, llama_hidden_dim
from sam3d.annotate.teacher.checkpoint import SAM3D_PREFIX
from sam3d.annotate.teacher.weights import write_random_teacher

P = SAM3D_PREFIX
ARCH = PRESETS["tiny"]


def _images(n=2, seed=0):
    return torch.randn(n, 3, 518, 518, generator=torch.Generator().manual_seed(seed))


def _randomise(module: torch.nn.Module, seed: int) -> None:
    """Unit-scale random weights everywhere (random init leaves layer scales at 1e-5: blocks would not count)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for _, p in module.named_parameters():
            p.copy_(torch.randn(p.shape, generator=gen) / (p[0].numel() ** 0.5 if p.dim() >= 2 else 4.0))


def _timm_to_hub(timm_sd: dict, cls_pos: torch.Tensor) -> dict:
    """timm `vit_*_reg4_dinov2` -> torch-hub DINOv2 names: the hub keeps a CLS position in pos_embed and
    the CLS token without it, calls registers `register_tokens`, and has a `mask_token`."""
    hub = {k: v.clone() for k, v in timm_sd.items() if k not in ("reg_token", "cls_token", "pos_embed")}
    hub["register_tokens"] = timm_sd["reg_token"].clone()
    hub["cls_token"] = timm_sd["cls_token"] - cls_pos
    hub["pos_embed"] = torch.cat([cls_pos, timm_sd["pos_embed"]], dim=1)
    hub["mask_token"] = torch.zeros(1, timm_sd["cls_token"].shape[-1])
    return hub


def _sam3d_checkpoint(path, hub: dict, projection: dict | None, idx_emb: torch.Tensor | None, pickle=True):
    """`ss_generator.ckpt` as SAM 3D ships it: the RGB backbone (module_list.0), the mask backbone
    (module_list.1, a copy), the point-map embedder, the projections, idx_emb and generator weights."""
    sd = {}
    for k, v in hub.items():
        sd[P + "module_list.0.backbone." + k] = v
        sd[P + "module_list.1.backbone." + k] = v.clone()
    sd[P + "module_list.2.patch_embed.weight"] = torch.randn(8, 3)
    for i in (0, 1):
        for k, v in (projection or {}).items():
            sd[P + f"projection_nets.{i}." + k] = v if i == 0 else torch.randn_like(v)
    if idx_emb is not None:
        sd[P + "idx_emb"] = idx_emb
    sd["_base_models.generator.blocks.0.weight"] = torch.randn(4, 4)
    if pickle:
        torch.save(
            {
                "state_dict": sd,
                "epoch": 3,
                "global_step": 1000,
                "pytorch-lightning_version": "2.3.3",
                "hyper_parameters": argparse.Namespace(lr=1e-4, name="ss_generator"),
            },
            path,
        )
    else:
        save_file({k: v.contiguous() for k, v in sd.items()}, str(path))
    return path


def _projection_from(model: TeacherModel) -> tuple[dict, torch.Tensor]:
    """Our SamProjection -> SAM 3D's `nn.Sequential(LayerNorm, FeedForward)` names."""
    p = model.projection
    return (
        {
            "0.weight": p.norm.weight.data,
            "0.bias": p.norm.bias.data,
            "1.w1.weight": p.w1.weight.data,
            "1.w2.weight": p.w2.weight.data,
            "1.w3.weight": p.w3.weight.data,
        },
        model.idx_emb.data,
    )


@pytest.fixture(scope="module")
def source_model():
    """A tiny random teacher whose CLS token and CLS position are dyadic (few bits), so the hub's CLS
    position folds back into timm's CLS token without rounding: outputs can be compared bit for bit."""
    model = TeacherModel(ARCH, ProjectionArch(hidden_dim=llama_hidden_dim(ARCH.embed_dim)))
    _randomise(model, 1)
    with torch.no_grad():
        model.backbone.cls_token.copy_(torch.round(model.backbone.cls_token * 256) / 256)
    cls_pos = (
        torch.round(torch.randn(1, 1, ARCH.embed_dim, generator=torch.Generator().manual_seed(2)) * 64) / 256
    )
    return model.eval(), cls_pos


def test_sam3d_checkpoint_converts_and_loads_to_identical_outputs(tmp_path, source_model):
    model, cls_pos = source_model
    proj, idx = _projection_from(model)
    ckpt = _sam3d_checkpoint(
        tmp_path / "ss_generator.ckpt", _timm_to_hub(model.backbone.state_dict(), cls_pos), proj, idx
    )
    with pytest.raises(TeacherError, match="--trust-pickle"):
        convert_checkpoint(ckpt, tmp_path / "teacher")
    assert not (tmp_path / "teacher").exists()
    out = convert_checkpoint(ckpt, tmp_path / "teacher", trust_pickle=True, preset="tiny")
    assert sorted(p.name for p in out.iterdir()) == ["teacher.json", "teacher.safetensors"]
    keys = set(load_file(str(out / "teacher.safetensors")))
    assert {"idx_emb", "projection.w1.weight", "projection.norm.weight", "backbone.reg_token"} <= keys
    assert not any("mask_token" in k or "module_list" in k for k in keys)
    teacher = load_teacher(out)
    assert teacher.info.arch == ARCH and teacher.info.projection.hidden_dim == llama_hidden_dim(
        ARCH.embed_dim
    )
    assert teacher.info.source["sha256"] and teacher.info.source["kind"] == "sam3d"
    x = _images()
    with torch.inference_mode():
        for group in (None, 0, 1):  # DINOv2 tokens; projected as the crop; projected as the full frame
            expect = model(x, group).reshape(2, 37, 37, -1)
            assert torch.equal(teacher.encode(x, group), expect), group
    # The same tensors as .safetensors need no pickle at all.
    st = _sam3d_checkpoint(
        tmp_path / "ss_generator.safetensors",
        _timm_to_hub(model.backbone.state_dict(), cls_pos),
        proj,
        idx,
        pickle=False,
    )
    again = load_teacher(convert_checkpoint(st, tmp_path / "teacher2", preset="tiny"))
    assert torch.equal(again.encode(x[:1], 1), teacher.encode(x[:1], 1))
    with pytest.raises(TeacherError, match="--overwrite"):
        convert_checkpoint(st, tmp_path / "teacher2", preset="tiny")
    with pytest.raises(TeacherError, match="is not the 'vit-l' preset's"):
        convert_checkpoint(st, tmp_path / "teacher3", preset="vit-l")
    # The head count is not in the weights: DINOv2's 64-wide heads by default, so 1 head here.
    assert load_teacher(convert_checkpoint(st, tmp_path / "teacher4")).arch.num_heads == 1


def _hf_to_hub(sd: dict, depth: int) -> dict:
    """transformers' Dinov2WithRegisters names -> torch-hub DINOv2 names (q, k, v fused as the hub does)."""
    e = "embeddings."
    hub = {
        "cls_token": sd[e + "cls_token"],
        "mask_token": sd[e + "mask_token"],
        "register_tokens": sd[e + "register_tokens"],
        "pos_embed": sd[e + "position_embeddings"],
        "patch_embed.proj.weight": sd[e + "patch_embeddings.projection.weight"],
        "patch_embed.proj.bias": sd[e + "patch_embeddings.projection.bias"],
        "norm.weight": sd["layernorm.weight"],
        "norm.bias": sd["layernorm.bias"],
    }
    for i in range(depth):
        h, b = f"encoder.layer.{i}.", f"blocks.{i}."
        for kind in ("weight", "bias"):
            hub[b + "attn.qkv." + kind] = torch.cat(
                [sd[h + f"attention.attention.{n}.{kind}"] for n in ("query", "key", "value")]
            )
            hub[b + "attn.proj." + kind] = sd[h + "attention.output.dense." + kind]
            for n in ("norm1", "norm2", "mlp.fc1", "mlp.fc2"):
                hub[b + f"{n}.{kind}"] = sd[h + f"{n}.{kind}"]
        hub[b + "ls1.gamma"] = sd[h + "layer_scale1.lambda1"]
        hub[b + "ls2.gamma"] = sd[h + "layer_scale2.lambda1"]
    return hub


def test_conversion_agrees_with_transformers_dinov2_with_registers(tmp_path):
    """An independent DINOv2-reg implementation (transformers) with hub weights: SAM 3D's encoder output
    `x_norm_patchtokens`, and SAM 3D's projection written out with plain torch ops."""
    from transformers import Dinov2WithRegistersConfig, Dinov2WithRegistersModel

    cfg = Dinov2WithRegistersConfig(
        hidden_size=ARCH.embed_dim,
        num_hidden_layers=ARCH.depth,
        num_attention_heads=ARCH.num_heads,
        intermediate_size=ARCH.mlp_hidden,
        image_size=518,
        patch_size=14,
        num_register_tokens=4,
        layerscale_value=1.0,
    )
    hf = Dinov2WithRegistersModel(cfg).eval()
    _randomise(hf, 3)
    hidden = llama_hidden_dim(ARCH.embed_dim)
    g = torch.Generator().manual_seed(4)
    proj = {
        "0.weight": 1 + 0.1 * torch.randn(ARCH.embed_dim, generator=g),
        "0.bias": 0.1 * torch.randn(ARCH.embed_dim, generator=g),
        "1.w1.weight": torch.randn(hidden, ARCH.embed_dim, generator=g) / 8,
        "1.w2.weight": torch.randn(ARCH.embed_dim, hidden, generator=g) / 16,
        "1.w3.weight": torch.randn(hidden, ARCH.embed_dim, generator=g) / 8,
    }
    idx = torch.randn(3, ARCH.embed_dim, generator=g)
    ckpt = _sam3d_checkpoint(
        tmp_path / "ss_generator.ckpt", _hf_to_hub(hf.state_dict(), ARCH.depth), proj, idx
    )
    teacher = load_teacher(convert_checkpoint(ckpt, tmp_path / "teacher", trust_pickle=True, preset="tiny"))
    x = _images(1, seed=5)
    with torch.inference_mode():
        tokens = hf(pixel_values=x).last_hidden_state[:, 5:]  # CLS + 4 registers first
        ours = teacher.encode(x)
        torch.testing.assert_close(ours.reshape(1, -1, ARCH.embed_dim), tokens, atol=2e-4, rtol=1e-4)
        n = F.layer_norm(tokens, (ARCH.embed_dim,), proj["0.weight"], proj["0.bias"], eps=1e-5)
        projected = (F.silu(n @ proj["1.w1.weight"].T) * (n @ proj["1.w3.weight"].T)) @ proj["1.w2.weight"].T
        for group in (0, 1):
            torch.testing.assert_close(
                teacher.encode(x, group).reshape(1, -1, ARCH.embed_dim),
                projected + idx[group],
                atol=2e-4,
                rtol=1e-4,
            )


@pytest.mark.parametrize(
    "drop,message",
    [
        (
            "module_list.0.backbone.blocks.1.attn.qkv.weight",
            "missing " + P + "module_list.0.backbone.blocks.1.attn.qkv.weight",
        ),
        (
            "module_list.0.backbone.register_tokens",
            "missing tensor " + P + "module_list.0.backbone.register_tokens",
        ),
        ("projection_nets.0.1.w3.weight", "missing " + P + "projection_nets.0.1.w3.weight"),
        ("idx_emb", "missing tensor " + P + "idx_emb"),
    ],
)
def test_checkpoint_with_a_missing_key_is_refused_by_name(tmp_path, source_model, drop, message):
    model, cls_pos = source_model
    proj, idx = _projection_from(model)
    path = _sam3d_checkpoint(
        tmp_path / "ss.safetensors",
        _timm_to_hub(model.backbone.state_dict(), cls_pos),
        proj,
        idx,
        pickle=False,
    )
    sd = load_file(str(path))
    del sd[P + drop]
    save_file(sd, str(path))
    with pytest.raises(
        TeacherError, match="^" + str(path).replace(".", r"\.") + ": .*" + message.replace(".", r"\.")
    ):
        convert_checkpoint(path, tmp_path / "teacher")
    assert not (tmp_path / "teacher").exists()


def test_checkpoint_with_unexpected_or_misshapen_tensors_is_refused(tmp_path, source_model):
    model, cls_pos = source_model
    proj, idx = _projection_from(model)
    hub = _timm_to_hub(model.backbone.state_dict(), cls_pos)
    extra = dict(hub, **{"blocks.0.attn.q_bias": torch.zeros(ARCH.embed_dim)})
    path = _sam3d_checkpoint(tmp_path / "a.safetensors", extra, proj, idx, pickle=False)
    with pytest.raises(TeacherError, match="unexpected .*module_list.0.backbone.blocks.0.attn.q_bias"):
        convert_checkpoint(path, tmp_path / "t1")
    bad = dict(hub, **{"norm.weight": torch.ones(ARCH.embed_dim + 1)})
    path = _sam3d_checkpoint(tmp_path / "b.safetensors", bad, proj, idx, pickle=False)
    with pytest.raises(TeacherError, match=r"backbone.norm.weight has shape \(65,\), expected \(64,\)"):
        convert_checkpoint(path, tmp_path / "t2")
    # Without the projection, it need not be there (a DINOv2-only teacher from SAM 3D's weights).
    path = _sam3d_checkpoint(tmp_path / "c.safetensors", hub, None, None, pickle=False)
    t = load_teacher(convert_checkpoint(path, tmp_path / "t3", projection=False, preset="tiny"))
    assert not t.has_projection


def test_teacher_folder_loads_strictly(tmp_path, tiny_teacher_dir):
    import shutil

    folder = tmp_path / "t"
    shutil.copytree(tiny_teacher_dir, folder)
    sd = load_file(str(folder / "teacher.safetensors"))
    missing = dict(sd)
    del missing["backbone.blocks.0.mlp.fc2.bias"]
    save_file(missing, str(folder / "teacher.safetensors"))
    with pytest.raises(TeacherError, match="missing backbone.blocks.0.mlp.fc2.bias"):
        load_teacher(folder)
    save_file(dict(sd, extra=torch.zeros(1)), str(folder / "teacher.safetensors"))
    with pytest.raises(TeacherError, match="unexpected extra"):
        load_teacher(folder)
    (folder / "teacher.json").unlink()
    with pytest.raises(TeacherError, match="not a teacher folder"):
        load_teacher(folder)
    with pytest.raises(TeacherError, match="neither a teacher folder nor a .safetensors file"):
        load_teacher(tmp_path / "nothing.bin")


def test_public_dinov2_weights_work_through_the_same_interface(tmp_path):
    """timm's own format (a `vit_*_reg4_dinov2` model.safetensors) loads directly; the hub's `.pth`
    converts with `source="dinov2"`. Both give the plain DINOv2 baseline (no projection). Public DINOv2
    models all have 64-wide heads, which is what a file without a config is read with."""
    arch = ViTArch(embed_dim=64, depth=2, num_heads=1)
    backbone = build_backbone(arch).eval()
    _randomise(backbone, 7)
    save_file(
        {k: v.contiguous() for k, v in backbone.state_dict().items()}, str(tmp_path / "model.safetensors")
    )
    teacher = load_teacher(tmp_path / "model.safetensors")
    assert (
        teacher.info.arch == arch and not teacher.has_projection and teacher.info.name.startswith("dinov2-")
    )
    x = _images(1, seed=8)
    with torch.inference_mode():
        expect = backbone.forward_features(x)[:, 5:].reshape(1, 37, 37, -1)
        assert torch.equal(teacher.encode(x), expect)
        torch.save(
            _timm_to_hub(backbone.state_dict(), torch.zeros(1, 1, ARCH.embed_dim)), tmp_path / "hub.pth"
        )
        hub = load_teacher(
            convert_checkpoint(tmp_path / "hub.pth", tmp_path / "t", source="dinov2", trust_pickle=True)
        )
        assert torch.equal(hub.encode(x), expect)
        folder = load_teacher(
            convert_checkpoint(tmp_path / "model.safetensors", tmp_path / "t2", source="dinov2")
        )
        assert torch.equal(folder.encode(x), expect) and folder.info.source["kind"] == "dinov2"
    with pytest.raises(TeacherError, match="no SAM 3D projection"):
        from sam3d.annotate.teacher import TargetConfig

        hub.group(TargetConfig(projection=True))


def test_vit_l_preset_is_timms_vit_large_patch14_reg4_dinov2():
    import timm

    with torch.device("meta"):
        ours = build_backbone(PRESETS["vit-l"]).state_dict()
        ref = timm.create_model(
            "vit_large_patch14_reg4_dinov2", pretrained=False, img_size=518, num_classes=0
        )
    assert {k: tuple(v.shape) for k, v in ours.items()} == {
        k: tuple(v.shape) for k, v in ref.state_dict().items()
    }
    assert tuple(ours["pos_embed"].shape) == (1, 37 * 37, 1024) and tuple(ours["reg_token"].shape) == (
        1,
        4,
        1024,
    )
    assert llama_hidden_dim(1024) == 2816  # SAM 3D's projection_nets hidden width
    assert ViTArch().grid == 37 and PRESETS["tiny"].grid == 37


def test_random_teacher_is_deterministic(tmp_path):
    a = load_file(str(write_random_teacher(tmp_path / "a", seed=3) / "teacher.safetensors"))
    b = load_file(str(write_random_teacher(tmp_path / "b", seed=3) / "teacher.safetensors"))
    c = load_file(str(write_random_teacher(tmp_path / "c", seed=4) / "teacher.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a) and not torch.equal(a["idx_emb"], c["idx_emb"])
    with pytest.raises(TeacherError, match="unknown teacher preset"):
        write_random_teacher(tmp_path / "d", "huge")


def test_random_teacher_bytes_are_the_same_in_every_write(tmp_path):
    """The weights' sha256 is in the manifest and the teacher step's config hash: every write of the same
    seed must give the same file. (safetensors keeps metadata in a hash map whose order changes from map to
    map, in one process too, so a second metadata key made the bytes one of two.)"""
    digests = set()
    for i in range(8):
        folder = write_random_teacher(tmp_path / f"t{i}", "tiny", seed=0)
        digests.add(hashlib.sha256((folder / "teacher.safetensors").read_bytes()).hexdigest())
    assert len(digests) == 1
