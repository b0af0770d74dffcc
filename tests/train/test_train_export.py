"""`sam3d export`: a plain lerobot pi0 that loads with PI0Policy.from_pretrained and acts like the aligned one."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file

from sam3d.train.export import ExportConfig, ExportError, load_plain_pi0
from sam3d.train.export import run as export


@pytest.fixture(scope="module")
def exported(aligned_run, tmp_path_factory):
    return export(
        ExportConfig(checkpoint=str(aligned_run), out=str(tmp_path_factory.mktemp("export") / "pi0"))
    )


def test_exported_checkpoint_is_plain_pi0_without_the_projector(exported, aligned_run):
    config = json.loads((exported / "config.json").read_text())
    assert config["type"] == "pi0"
    assert not {"align_layer", "align_alpha", "teacher_dim", "tiny", "tokenizer_name"} & config.keys()
    weights = load_file(str(exported / "model.safetensors"))
    source = load_file(str(aligned_run / "checkpoints" / "last" / "pretrained_model" / "model.safetensors"))
    assert not [k for k in weights if k.startswith("align_projector")]
    assert weights.keys() == {k for k in source if not k.startswith("align_projector.")}
    assert all(torch.equal(weights[k], source[k]) for k in weights)
    # The tokenizer travels with it and the preprocessor points at the copy.
    pre = json.loads((exported / "policy_preprocessor.json").read_text())
    (tok,) = [
        s["config"]["tokenizer_name"] for s in pre["steps"] if s.get("registry_name") == "tokenizer_processor"
    ]
    assert (
        tok == str(exported.resolve() / "tokenizer") and (exported / "tokenizer" / "tokenizer.json").is_file()
    )


def test_plain_pi0_from_pretrained_gives_the_aligned_policys_actions(
    exported, aligned_run, lerobot_dataset_root
):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.pi0 import PI0Policy
    from lerobot.processor import PolicyProcessorPipeline
    from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action

    from sam3d.train.policy.modeling_pi0_align import PI0AlignPolicy
    from sam3d.train.tiny import tiny_pi0, tiny_spec_of

    aligned = PI0AlignPolicy.from_pretrained(aligned_run / "checkpoints" / "last" / "pretrained_model")
    with tiny_pi0(tiny_spec_of(exported)):
        plain = PI0Policy.from_pretrained(exported)  # lerobot's own loader, as a user would call it
    # Not lerobot's silent random fallback: every weight is the trained one.
    trained = aligned.state_dict()
    assert all(torch.equal(v, trained[k]) for k, v in plain.state_dict().items())

    # RGB + language (+ state), through the exported preprocessor, as lerobot-eval would feed it.
    pre = PolicyProcessorPipeline.from_pretrained(exported, config_filename="policy_preprocessor.json")
    post = PolicyProcessorPipeline.from_pretrained(
        exported,
        config_filename="policy_postprocessor.json",
        to_transition=policy_action_to_transition,
        to_output=transition_to_policy_action,
    )
    frame = LeRobotDataset("sam3d/synthetic", root=lerobot_dataset_root, video_backend="pyav")[17]
    obs = {k: frame[k] for k in ("observation.images.front", "observation.images.wrist", "observation.state")}
    batch = pre(obs | {"task": frame["task"]})
    assert not [k for k in batch if k.startswith("observation.align")]
    cfg = plain.config
    noise = torch.randn(1, cfg.chunk_size, cfg.max_action_dim, generator=torch.Generator().manual_seed(0))
    a_plain = plain.predict_action_chunk(batch, noise=noise)
    a_aligned = aligned.predict_action_chunk(batch, noise=noise)
    assert a_plain.shape == (1, cfg.chunk_size, 4)
    assert torch.equal(a_plain, a_aligned)
    # And through the postprocessor (unnormalised with the dataset's statistics).
    actions = post(a_plain)
    assert actions.shape == (1, cfg.chunk_size, 4) and torch.isfinite(actions).all()
    assert torch.equal(load_plain_pi0(exported).predict_action_chunk(batch, noise=noise), a_plain)


def test_export_refuses_what_it_cannot_export(exported, aligned_run, tmp_path):
    with pytest.raises(ExportError, match="a 'pi0' checkpoint"):
        export(ExportConfig(checkpoint=str(exported), out=str(tmp_path / "again")))
    with pytest.raises(ExportError, match="not empty"):
        export(ExportConfig(checkpoint=str(aligned_run), out=str(exported)))
    with pytest.raises(ExportError, match="no EMA weights"):
        export(ExportConfig(checkpoint=str(aligned_run), out=str(tmp_path / "ema"), ema=True))
    with pytest.raises(ExportError, match="no pi0_align checkpoint here"):
        export(ExportConfig(checkpoint=str(tmp_path), out=str(tmp_path / "x")))


def test_training_starts_from_a_plain_pi0_checkpoint(exported, sample_store, tiny_cfg, tmp_path):
    """`--init` with a plain pi0 (as lerobot/pi0_base is): every base weight is the checkpoint's."""
    from sam3d.train.loop import run

    out = run(tiny_cfg(sample_store, tmp_path / "init", steps=1, init=str(exported), lr=1e-12, lr_end=1e-13))
    base = load_file(str(exported / "model.safetensors"))
    after = load_file(str(out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors"))
    assert {k for k in after if k not in base} == {k for k in after if k.startswith("align_projector.")}
    for k, v in base.items():  # one step at lr 1e-12 moves nothing measurably
        torch.testing.assert_close(after[k], v, rtol=0, atol=1e-9, msg=k)
