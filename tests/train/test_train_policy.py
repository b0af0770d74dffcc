"""The `pi0_align` policy on a tiny real pi0: capture, loss, gradient routing, masking, weight loading."""

from __future__ import annotations

import pytest
import torch

from sam3d.train.losses import masked_normalized_mse
from sam3d.train.policy.modeling_pi0_align import (
    ALIGN_MASK,
    ALIGN_TOKENS,
    PI0AlignPolicy,
    WeightsMismatchError,
    load_weights,
)

FRONT, WRIST = "observation.images.front", "observation.images.wrist"


def _prefix_hidden_states(policy, batch):
    """Independent reference: HF `hidden_states` of a prefix-only pass through the same Gemma (the prefix
    never attends to the suffix, so its residual stream is the training pass's)."""
    from lerobot.policies.common.vla_utils import make_att_2d_masks, prepare_attention_masks_4d

    images, img_masks = policy._preprocess_images(batch)
    embs, pad, att = policy.model.embed_prefix(
        images, img_masks, batch["observation.language.tokens"], batch["observation.language.attention_mask"]
    )
    mask4d = prepare_attention_masks_4d(make_att_2d_masks(pad, att))
    out = policy.language_model(
        inputs_embeds=embs,
        attention_mask=mask4d,
        position_ids=torch.cumsum(pad, 1) - 1,
        output_hidden_states=True,
    )
    return out.hidden_states


def test_capture_is_layer_m_output_at_image_tokens_and_loss_is_the_documented_one(
    make_align_config, make_batch
):
    torch.manual_seed(0)
    cfg = make_align_config(align_layer=2)
    policy = PI0AlignPolicy(cfg).train()
    batch = make_batch(cfg, b=2)
    captured = []
    hook = policy.language_model.layers[2].input_layernorm.register_forward_pre_hook(
        lambda m, a: captured.append(a[0].detach().clone())
    )
    flow, align, _ = policy.compute_losses(batch)
    hook.remove()

    ref = _prefix_hidden_states(policy, batch)[2]  # output of the 2nd layer, B (2*L+lang) W
    n_prefix = ref.shape[1]
    torch.testing.assert_close(captured[0][:, :n_prefix], ref, rtol=1e-4, atol=1e-5)
    # The loss from first principles: project the object tokens of each camera, normalised MSE summed over D_T.
    n = cfg.tokens_per_camera
    image = ref[:, : 2 * n].unflatten(1, (2, n))
    with torch.no_grad():
        pred = policy.align_projector(image)  # B V L D_T
    expected = masked_normalized_mse(pred.flatten(1, 2), batch[ALIGN_TOKENS], batch[ALIGN_MASK].flatten(1))
    torch.testing.assert_close(align.detach(), expected, rtol=1e-4, atol=1e-5)
    assert 0.0 < float(align.detach()) <= 4.0 and torch.isfinite(flow)

    loss, info = policy(batch)
    assert info["align_loss"] > 0 and info["flow_loss"] > 0


def test_align_gradient_reaches_vision_tower_and_layers_up_to_m_only(make_align_config, make_batch):
    torch.manual_seed(0)
    m = 2
    cfg = make_align_config(align_layer=m)  # tiny Gemma of 4 layers: align after layer 2
    policy = PI0AlignPolicy(cfg).train()
    _, align, _ = policy.compute_losses(make_batch(cfg))
    align.backward()

    def grads(module):
        return [p.grad for p in module.parameters()]

    pali = policy.model.paligemma_with_expert.paligemma.model
    assert all(g is not None and g.abs().sum() > 0 for g in grads(pali.vision_tower)), (
        "vision tower gets no gradient"
    )
    for i, layer in enumerate(policy.language_model.layers):
        got = [g for g in grads(layer) if g is not None and g.abs().sum() > 0]
        if i < m:  # layers 1..m (1-based)
            assert len(got) == len(grads(layer)), f"layer {i + 1} <= m={m} lacks gradient"
        else:
            assert not got, f"layer {i + 1} > m={m} received alignment gradient"

    def silent(g):  # no gradient, or an exactly-zero one (the joint attention's masked suffix keys)
        return g is None or not g.abs().sum()

    assert all(silent(g) for g in grads(policy.language_model.norm))
    assert all(silent(g) for g in grads(policy.model.paligemma_with_expert.gemma_expert))
    assert all(silent(g) for g in grads(policy.model.action_out_proj))
    assert all(g is not None for g in grads(policy.align_projector))


def test_gradient_checkpointing_keeps_the_first_capture(make_align_config, make_batch):
    """Under checkpointing the hook fires again in backward (recomputation); the loss and every gradient
    must be those of the run without checkpointing."""
    results = []
    for gc in (False, True):
        torch.manual_seed(0)
        cfg = make_align_config(gradient_checkpointing=gc)
        policy = PI0AlignPolicy(cfg).train()
        calls = []
        policy.language_model.layers[cfg.align_layer].input_layernorm.register_forward_pre_hook(
            lambda m, a, calls=calls: calls.append(1)
        )
        torch.manual_seed(1)
        loss, info = policy(make_batch(cfg))
        loss.backward()
        results.append(
            (
                len(calls),
                info,
                {k: p.grad.clone() for k, p in policy.named_parameters() if p.grad is not None},
            )
        )
    (calls0, info0, g0), (calls1, info1, g1) = results
    assert calls0 == 1 and calls1 == 3  # 1 forward + 2 recomputations (nested checkpoints)
    assert info0["align_loss"] == pytest.approx(info1["align_loss"], rel=1e-6)
    assert info0["flow_loss"] == pytest.approx(info1["flow_loss"], rel=1e-6)
    assert g0.keys() == g1.keys()
    for k in g0:
        torch.testing.assert_close(g0[k], g1[k], rtol=1e-4, atol=1e-6, msg=k)


def test_missing_camera_and_frames_without_target_contribute_nothing(make_align_config, make_batch):
    torch.manual_seed(0)
    cfg = make_align_config()
    policy = PI0AlignPolicy(cfg).train()
    batch = make_batch(cfg, b=2)
    mask, tokens = batch[ALIGN_MASK], batch[ALIGN_TOKENS]

    # The wrist camera absent from the batch: lerobot pads its slot; only the front's targets may count.
    no_wrist = {k: v for k, v in batch.items() if k != WRIST}
    torch.manual_seed(3)
    _, align_missing, _ = policy.compute_losses(no_wrist)
    front_only = mask.clone()
    front_only[:, 1] = False
    keep = mask.nonzero()[:, 1] == 0
    torch.manual_seed(3)
    _, align_front, _ = policy.compute_losses(no_wrist | {ALIGN_MASK: front_only, ALIGN_TOKENS: tokens[keep]})
    torch.testing.assert_close(align_missing, align_front)

    # No object token anywhere: 0 exactly, finite gradients (no NaN from an empty mean).
    empty = batch | {ALIGN_MASK: torch.zeros_like(mask), ALIGN_TOKENS: tokens[:0]}
    loss, info = policy(empty)
    loss.backward()
    assert info["align_loss"] == 0.0
    assert all(torch.isfinite(p.grad).all() for p in policy.parameters() if p.grad is not None)
    assert policy.align_projector[1].weight.grad is not None  # a gradient path exists (DDP needs it)

    # Inference never arms the hook: nothing is captured and the projector is not run.
    policy.eval()
    policy.predict_action_chunk({k: v for k, v in batch.items() if not k.startswith("observation.align")})
    assert policy._captured is None


def test_a_batch_never_joined_is_refused_unless_alpha_is_zero(make_align_config, make_batch):
    """Without `observation.align.*` a policy that is to align would train the action loss alone, silently:
    it refuses, naming `align_store`; `align_alpha = 0` (the baseline) trains on it."""
    from sam3d.train.policy.modeling_pi0_align import UnjoinedBatchError

    torch.manual_seed(0)
    cfg = make_align_config()
    policy = PI0AlignPolicy(cfg).train()
    bare = make_batch(cfg, targets=False)
    with pytest.raises(UnjoinedBatchError, match=r"--policy\.align_store=DIR"):
        policy(bare)
    policy.config.align_alpha = 0.0
    loss, info = policy(bare)
    assert info["align_loss"] == 0.0 and loss.item() == pytest.approx(info["flow_loss"])


@pytest.fixture(scope="module")
def plain_tiny_checkpoint(tmp_path_factory, make_align_config):
    """A tiny plain pi0 (lerobot's PI0Policy) saved with save_pretrained."""
    from lerobot.policies.pi0 import PI0Config, PI0Policy

    from sam3d.train.tiny import tiny_pi0

    align_cfg = make_align_config()
    cfg = PI0Config(**{k: getattr(align_cfg, k) for k in PI0Config.__dataclass_fields__ if k != "type"})
    torch.manual_seed(5)
    with tiny_pi0(align_cfg.tiny):
        policy = PI0Policy(cfg)
    out = tmp_path_factory.mktemp("pi0") / "pi0_tiny"
    policy.save_pretrained(out)
    return out, policy


def test_init_from_pretrained_pi0_loads_every_base_weight_only_projector_new(
    plain_tiny_checkpoint, make_align_config
):
    path, base = plain_tiny_checkpoint
    torch.manual_seed(99)  # a different random init, so a silent fallback would be visible
    policy = PI0AlignPolicy(make_align_config())
    load_weights(policy, path, allow_missing=("align_projector.",), fix_keys=True)
    own = policy.state_dict()
    for k, v in base.state_dict().items():
        assert torch.equal(own[k], v), k
    assert {k for k in own if k not in base.state_dict()} == {
        k for k in own if k.startswith("align_projector.")
    }


def test_base_checkpoints_with_tied_embeddings_load_but_never_without_the_embedding(
    plain_tiny_checkpoint, make_align_config, tmp_path
):
    from safetensors.torch import load_file, save_file

    from sam3d.train.policy.modeling_pi0_align import BASE_INIT_MAY_MISS

    path, base = plain_tiny_checkpoint
    state = load_file(str(path / "model.safetensors"))
    embed = "model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"
    head = "model.paligemma_with_expert.paligemma.lm_head.weight"
    expert_head = "model.paligemma_with_expert.gemma_expert.lm_head.weight"

    def variant(name, drop):
        (tmp_path / name).mkdir()
        save_file(
            {k: v for k, v in state.items() if k not in drop}, str(tmp_path / name / "model.safetensors")
        )
        return tmp_path / name

    # Only the embedding kept (pi0 never reads the heads): loads.
    policy = PI0AlignPolicy(make_align_config())
    load_weights(
        policy, variant("no_heads", {head, expert_head}), allow_missing=BASE_INIT_MAY_MISS, fix_keys=True
    )
    assert torch.equal(policy.state_dict()[embed], state[embed])
    # Only the head kept (tied on save): lerobot's key fix copies it into the embedding.
    policy = PI0AlignPolicy(make_align_config())
    load_weights(policy, variant("no_embed", {embed}), allow_missing=BASE_INIT_MAY_MISS, fix_keys=True)
    assert torch.equal(policy.state_dict()[embed], state[head])
    # Neither: the language embedding would stay random, so it is refused.
    with pytest.raises(WeightsMismatchError, match="embed_tokens"):
        load_weights(
            policy, variant("neither", {embed, head}), allow_missing=BASE_INIT_MAY_MISS, fix_keys=True
        )


def test_mismatching_or_missing_checkpoints_are_refused(plain_tiny_checkpoint, make_align_config, tmp_path):
    from safetensors.torch import load_file, save_file

    from sam3d.train.tiny import TinyPi0Spec

    path, _ = plain_tiny_checkpoint
    # Other sizes (a wider Gemma): shape mismatches, not a partially random model.
    wide = PI0AlignPolicy(make_align_config(tiny=TinyPi0Spec(width=128, mlp_dim=1024)))
    with pytest.raises(WeightsMismatchError, match="shape mismatches"):
        load_weights(wide, path, allow_missing=("align_projector.",), fix_keys=True)
    policy = PI0AlignPolicy(make_align_config())
    # The projector is only allowed missing when initialising from a base pi0.
    with pytest.raises(WeightsMismatchError, match=r"missing \(e\.g\. align_projector"):
        load_weights(policy, path)
    # A checkpoint with a base weight removed.
    state = load_file(str(path / "model.safetensors"))
    state.pop(next(k for k in state if "vision_tower" in k))
    cut = tmp_path / "cut"
    cut.mkdir()
    save_file(state, str(cut / "model.safetensors"))
    with pytest.raises(WeightsMismatchError, match="1 missing"):
        load_weights(policy, cut, allow_missing=("align_projector.",), fix_keys=True)
    # No weights file, and a hub id that is not in the (offline) cache: errors, never a random model.
    with pytest.raises(WeightsMismatchError, match="no model.safetensors"):
        load_weights(policy, tmp_path)
    with pytest.raises(WeightsMismatchError, match="cannot get the weights"):
        load_weights(policy, "lerobot/pi0_base_not_cached")
    # pi0_align's own from_pretrained refuses a plain pi0 checkpoint.
    with pytest.raises(WeightsMismatchError, match="'pi0' checkpoint"):
        PI0AlignPolicy.from_pretrained(path)


def test_aligned_checkpoint_round_trip(make_align_config, tmp_path):
    torch.manual_seed(0)
    policy = PI0AlignPolicy(make_align_config())
    policy.save_pretrained(tmp_path / "ck")
    loaded = PI0AlignPolicy.from_pretrained(tmp_path / "ck")
    assert loaded.config.tiny == policy.config.tiny and loaded.config.align_layer == policy.config.align_layer
    for (k, a), b in zip(policy.state_dict().items(), loaded.state_dict().values(), strict=True):
        assert torch.equal(a, b), k


def test_pi0_libero_preset_builds_the_real_size_policy(sample_store, tmp_path):
    """The real recipe's policy, built on the meta device (no memory): Gemma-2B with the hook on layer 12's
    output, the 2048 -> 2048 -> 1024 projector, the empty third camera slot; the 64-d sample store is refused."""
    from sam3d.schemas.store import StoreReader
    from sam3d.train.presets import preset
    from sam3d.train.run_setup import build_policy_config
    from sam3d.train.store_checks import StoreMismatchError, check_store, open_dataset_meta

    store = StoreReader(sample_store)
    meta = open_dataset_meta(store)
    cfg = build_policy_config(preset("pi0_libero"), store.manifest, meta, tmp_path)
    cfg.device = "meta"
    with torch.device("meta"):
        policy = PI0AlignPolicy(cfg)
    lm = policy.language_model
    assert len(lm.layers) == 18 and lm.config.hidden_size == 2048 and cfg.align_layer == 12
    assert policy._hook.id in lm.layers[12].input_layernorm._forward_pre_hooks
    assert [tuple(policy.align_projector[i].weight.shape) for i in (1, 3)] == [(2048, 2048), (1024, 2048)]
    n = sum(p.numel() for p in policy.parameters())
    assert 4.0e9 < n < 4.1e9  # lerobot's pi0 (with its two unused LM heads) + the 6.3 M projector
    assert cfg.camera_keys == [FRONT, WRIST] and "observation.images.empty_camera_0" in cfg.image_features
    assert (cfg.chunk_size, cfg.max_action_dim, cfg.tokenizer_max_length) == (50, 32, 48)
    with pytest.raises(StoreMismatchError, match="teacher dimension: store D_T 64"):
        check_store(store.manifest, cfg, meta, store)


def test_tiny_pi0_patch_is_scoped_and_nests_only_with_the_same_spec(make_align_config):
    from lerobot.policies.pi0 import modeling_pi0 as m

    from sam3d.train.tiny import TinyPi0Spec, tiny_pi0

    original = m.get_gemma_config
    spec = TinyPi0Spec()
    with tiny_pi0(spec):
        assert m.get_gemma_config("gemma_2b").width == spec.width
        policy = PI0AlignPolicy(make_align_config(tiny=spec))  # patches itself again: same spec, fine
        with pytest.raises(ValueError, match="one size at a time"), tiny_pi0(TinyPi0Spec(width=128)):
            pass
    assert m.get_gemma_config is original and m.get_gemma_config("gemma_2b").width == 2048
    assert policy.language_model.config.hidden_size == spec.width
