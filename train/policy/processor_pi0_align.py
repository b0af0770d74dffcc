"""Pre/post-processors of `pi0_align`: exactly pi0's pipeline, with the tokenizer taken from the config.

lerobot's `make_pi0_pre_post_processors` hard-codes the gated `google/paligemma-3b-pt-224` tokenizer (a hub
call when the step is built); here `config.tokenizer_name` may also be a local directory, as the tiny
preset uses. The steps and their registry names are pi0's own, so the saved `policy_preprocessor.json`
loads in plain lerobot too. The alignment targets (`observation.align.*`) pass through unchanged: the
pipeline keeps `observation.*` keys and normalises only the features it has statistics for.

With `config.align_store` set (`lerobot-train --policy.align_store=DIR`), one more step comes first:
`AlignTargetJoinStep` looks the batch's targets up in the store by the global `index` that lerobot's
pipeline carries in the transition's complementary data, and adds them as `observation.align.mask` /
`observation.align.tokens`, so lerobot's own loop trains the same loss as `sam3d train`. A transition
without `index` (an environment's observation at inference) passes through untouched; the store is opened
on first use only. The step is saved by class path, so a saved pipeline reloads where `sam3d` is installed;
`sam3d export` drops it from the plain pi0 checkpoint.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.policies.pi0.processor_pi0 import Pi0NewLineProcessor
from lerobot.processor import (
    AbsoluteActionsProcessorStep,
    EnvTransition,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStep,
    RelativeActionsProcessorStep,
    TokenizerProcessorStep,
    TransitionKey,
    make_default_policy_processor_steps,
    make_policy_processor_pipelines,
)

from sam3d.train.policy.configuration_pi0_align import PI0AlignConfig


@dataclass
class AlignTargetJoinStep(ProcessorStep):
    """Adds the cached alignment targets of a batch, looked up by its global `index`, to its observation."""

    align_store: str

    def __post_init__(self):
        self._join = None

    def __call__(self, transition: EnvTransition) -> EnvTransition:
        index = (transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}).get("index")
        if index is None:
            return transition
        if self._join is None:
            from sam3d.train.join import TargetJoin
            from sam3d.train.store_checks import open_checked_store

            self._join = TargetJoin(open_checked_store(self.align_store))
        from sam3d.train.policy.modeling_pi0_align import ALIGN_MASK, ALIGN_TOKENS

        index = torch.as_tensor(index).reshape(-1).cpu().numpy()
        mask, tokens = self._join.targets(index)
        observation = dict(transition.get(TransitionKey.OBSERVATION) or {})
        observation[ALIGN_MASK] = torch.from_numpy(mask)
        observation[ALIGN_TOKENS] = torch.from_numpy(tokens)
        return {**transition, TransitionKey.OBSERVATION: observation}

    def get_config(self) -> dict[str, Any]:
        return {"align_store": self.align_store}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features  # the targets are training-only keys, not policy features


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
    join: list[ProcessorStep] = [AlignTargetJoinStep(config.align_store)] if config.align_store else []
    input_steps: list[ProcessorStep] = [
        *join,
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
