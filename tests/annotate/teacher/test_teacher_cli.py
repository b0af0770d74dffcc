"""`sam3d teacher`: the command group, its exit codes and messages, through the root CLI."""

from __future__ import annotations

import json

import pytest
import torch
import typer
from safetensors.torch import load_file, save_file
from typer.testing import CliRunner

from sam3d.cli import app

runner = CliRunner()


def test_teacher_is_a_group_on_the_root_cli_and_every_option_has_help():
    out = runner.invoke(app, ["--help"])
    assert out.exit_code == 0 and "teacher" in out.output
    from sam3d.annotate.teacher.cli import app as teacher_app

    group = typer.main.get_command(teacher_app)
    assert isinstance(group, typer.core.TyperGroup) and set(group.commands) == {"convert", "init", "info"}
    for name, cmd in group.commands.items():
        assert cmd.help, name
        for p in cmd.params:
            if p.param_type_name == "option" and p.name != "help":
                assert p.help, f"{name} --{p.name} has no help"
        out = runner.invoke(app, ["teacher", name, "--help"])
        assert out.exit_code == 0, out.output


def test_init_info_and_refusals(tmp_path):
    out = runner.invoke(app, ["teacher", "init", "--out", str(tmp_path / "t"), "--seed", "1"])
    assert out.exit_code == 0, out.output
    again = runner.invoke(app, ["teacher", "init", "--out", str(tmp_path / "t")])
    assert again.exit_code == 2 and "--overwrite" in again.output and "Traceback" not in again.output
    info = runner.invoke(app, ["teacher", "info", str(tmp_path / "t"), "--json"])
    assert info.exit_code == 0, info.output
    d = json.loads(info.output)
    assert (
        d["name"] == "random-tiny" and d["arch"]["embed_dim"] == 64 and d["projection"]["hidden_dim"] == 256
    )
    assert len(d["weights_sha256"]) == 64 and d["parameters"] > 100_000
    text = runner.invoke(app, ["teacher", "info", str(tmp_path / "t")])
    assert "ViT/14 width 64 depth 2 heads 2 registers 4 at 518 px: 37^2 tokens" in text.output
    assert "module_list.1 (mask DINOv2) yes, projection_nets.1 yes" in text.output
    assert "usable: --teacher-inputs image|image+mask, --teacher-projection on|off" in text.output
    assert d["parts"] == dict.fromkeys(
        ("image_backbone", "image_projection", "idx_emb", "mask_backbone", "mask_projection"), True
    )
    runner.invoke(
        app, ["teacher", "init", "--out", str(tmp_path / "b"), "--no-projection", "--no-mask-branch"]
    )
    bare = runner.invoke(app, ["teacher", "info", str(tmp_path / "b")])
    assert "usable: --teacher-inputs image, --teacher-projection off only" in bare.output, bare.output
    bad = runner.invoke(app, ["teacher", "info", str(tmp_path / "missing")])
    assert bad.exit_code == 2 and "neither a teacher folder" in bad.output


def _sam3d_ckpt(tmp_path, teacher_dir, drop=None):
    """A SAM 3D-layout Lightning pickle made from a teacher folder's tensors."""
    from sam3d.annotate.teacher.checkpoint import SAM3D_PREFIX as P

    sd = load_file(str(teacher_dir / "teacher.safetensors"))
    ck = {}
    for ours, module in (("backbone.", "module_list.0"), ("mask_backbone.", "module_list.1")):
        b = P + module + ".backbone."
        ck.update(
            {b + k[len(ours) :]: v for k, v in sd.items() if k.startswith(ours) and k != ours + "reg_token"}
        )
        ck[b + "register_tokens"] = sd[ours + "reg_token"]
        ck[b + "pos_embed"] = torch.cat([torch.zeros(1, 1, 64), sd[ours + "pos_embed"]], 1)
        ck[b + "mask_token"] = torch.zeros(1, 64)
    names = {
        "norm.weight": "0.weight",
        "norm.bias": "0.bias",
        "w1.weight": "1.w1.weight",
        "w2.weight": "1.w2.weight",
        "w3.weight": "1.w3.weight",
    }
    for ours, theirs in names.items():
        ck[P + "projection_nets.0." + theirs] = sd["projection." + ours]
        ck[P + "projection_nets.1." + theirs] = sd["mask_projection." + ours]
    ck[P + "idx_emb"] = sd["idx_emb"]
    if drop:
        del ck[P + drop]
    path = tmp_path / "ss_generator.ckpt"
    torch.save({"state_dict": ck, "epoch": 0}, path)
    return path


def test_convert_needs_trust_for_a_pickle_and_names_missing_tensors(tmp_path, tiny_teacher_dir):
    ckpt = _sam3d_ckpt(tmp_path, tiny_teacher_dir)
    out = runner.invoke(app, ["teacher", "convert", str(ckpt), "--out", str(tmp_path / "t")])
    assert out.exit_code == 2 and "--trust-pickle" in out.output and not (tmp_path / "t").exists()
    ok = runner.invoke(
        app,
        ["teacher", "convert", str(ckpt), "--out", str(tmp_path / "t"), "--trust-pickle", "--preset", "tiny"],
    )
    assert ok.exit_code == 0, ok.output
    assert "projection kept" in ok.output and "mask branch kept (backbone own)" in ok.output
    a, b = (
        load_file(str(tmp_path / "t/teacher.safetensors")),
        load_file(str(tiny_teacher_dir / "teacher.safetensors")),
    )
    assert set(a) == set(b) and all(torch.equal(a[k], b[k]) for k in a)
    cfg = json.loads((tmp_path / "t/teacher.json").read_text())
    assert cfg["source"]["kind"] == "sam3d" and cfg["source"]["file"] == "ss_generator.ckpt"
    broken = _sam3d_ckpt(tmp_path, tiny_teacher_dir, drop="module_list.0.backbone.blocks.0.ls2.gamma")
    bad = runner.invoke(
        app, ["teacher", "convert", str(broken), "--out", str(tmp_path / "t2"), "--trust-pickle"]
    )
    assert bad.exit_code == 2 and "Traceback" not in bad.output
    assert "missing _base_models.condition_embedder.module_list.0.backbone.blocks.0.ls2.gamma" in bad.output
    save_file({"x": torch.zeros(1)}, str(tmp_path / "other.safetensors"))
    bad = runner.invoke(
        app, ["teacher", "convert", str(tmp_path / "other.safetensors"), "--out", str(tmp_path / "t3")]
    )
    assert bad.exit_code == 2 and "no tensors under" in bad.output


@pytest.mark.parametrize(
    "argv", [["convert", "nope.ckpt", "--out", "x"], ["init", "--out", "x", "--preset", "huge"]]
)
def test_bad_arguments_exit_nonzero(tmp_path, argv):
    out = runner.invoke(app, ["teacher", *argv])
    assert out.exit_code == 2
