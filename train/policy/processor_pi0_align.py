"""Pre/post-processors of `pi0_align`: exactly pi0's pipeline, with the tokenizer taken from the config.

lerobot's `make_pi0_pre_post_processors` hard-codes the gated `google/paligemma-3b-pt-224` tokenizer (a hub
call when the step is built); here `config.tokenizer_name` may also be a local directory, as the tiny
preset uses. The steps and their registry names are pi0's own, so the saved `policy_preprocessor.json`
loads in plain lerobot too. The alignment targets (`observation.align.*`) pass through unchanged: the
pipeline keeps `observation.*` keys and normalises only the features it has statistics for.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.policies.pi0.processor_pi0 import Pi0NewLineProcessor
from lerobot.processor import (
    AbsoluteActionsProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    RelativeActionsProcessorStep,
    TokenizerProcessorStep,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)

from sam3d.train.policy.configuration_pi0_align import PI0AlignConfig


def make_pi0_align_pre_post_processors(
    config: PI0AlignConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    relative_step = RelativeActionsProcessorStep(
        enabled=config.use_relative_actions,
        exclude_joints=getattr(config, "relative_exclude_joints", []),
        action_names=getattr(config, "action_feature_names", None),
    )
    steps = make_default_policy_processor_steps(config, dataset_stats)
    input_steps: list[ProcessorStep] = [
        steps.rename_observations,
        steps.add_batch_dim,
        Pi0NewLineProcessor(),
        TokenizerProcessorStep(
            tokenizer_name=config.tokenizer_name,
            max_length=config.tokenizer_max_length,
            padding_side="right",
            padding="max_length",
        ),
        steps.to_device,
        relative_step,
        steps.normalize,
    ]
    output_steps: list[ProcessorStep] = [
        steps.unnormalize,
        AbsoluteActionsProcessorStep(enabled=config.use_relative_actions, relative_step=relative_step),
        steps.to_cpu,
    ]
    return make_policy_processor_pipelines(input_steps=input_steps, output_steps=output_steps)
