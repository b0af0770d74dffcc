"""A trained checkpoint as an evaluation policy: lerobot's policy class and its saved pre/post-processors.

A checkpoint is a lerobot policy folder (`config.json`, `model.safetensors`, `policy_preprocessor.json`,
`policy_postprocessor.json` and their state files), as `sam3d train`/`sam3d export` and `lerobot-train` write
it. Loading is strict: a missing or extra weight is an error, never a silently random model (lerobot's
`from_pretrained` only warns).
"""

from __future__ import annotations

import importlib
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import numpy as np

from sam3d.device import resolve_device
from sam3d.errors import UserError


class CheckpointError(UserError, ValueError):
    """The checkpoint folder is missing, incomplete, or its weights do not match its config."""


# Plugin policies that lerobot does not know by itself: importing the module registers the config type.
PLUGIN_POLICIES = {"pi0_align": "sam3d.train.policy.configuration_pi0_align"}


def _register_plugin(policy_type: str) -> None:
    module = PLUGIN_POLICIES.get(policy_type)
    if module is not None:
        importlib.import_module(module)


def checkpoint_dir(path: str | Path) -> Path:
    """Accept a policy folder, or a training run / checkpoint folder holding one (`pretrained_model/`)."""
    p = Path(path)
    for cand in (p, p / "pretrained_model", p / "checkpoints" / "last" / "pretrained_model"):
        if (cand / "config.json").is_file() and (cand / "model.safetensors").is_file():
            return cand
    if not p.exists():
        raise CheckpointError(f"{p}: no such checkpoint folder")
    raise CheckpointError(
        f"{p}: not a policy checkpoint (no config.json + model.safetensors here or in pretrained_model/)"
    )


def load_policy(path: str | Path, device: str = "auto", n_action_steps: int | None = None):
    """-> (policy in eval mode on `device`, preprocessor, postprocessor). `n_action_steps` sets how many
    actions of each predicted chunk are executed before the policy is queried again (replanning)."""
    import json

    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors

    folder = checkpoint_dir(path)
    device = resolve_device(device)
    policy_type = json.loads((folder / "config.json").read_text()).get("type")
    _register_plugin(policy_type)
    try:
        cfg = PreTrainedConfig.from_pretrained(folder)
    except Exception as e:  # draccus raises several types for a bad config
        raise CheckpointError(
            f"{folder / 'config.json'}: cannot be read as a lerobot policy config: {e}"
        ) from e
    cfg.device = device
    if n_action_steps is not None:
        if n_action_steps > getattr(cfg, "chunk_size", n_action_steps):
            raise CheckpointError(
                f"replan every {n_action_steps} steps, but the policy predicts chunks of {cfg.chunk_size}"
            )
        cfg.n_action_steps = n_action_steps
    policy = _build_and_load(folder, cfg)
    policy.to(device).eval()
    pre, post = make_pre_post_processors(
        cfg,
        pretrained_path=str(folder),
        preprocessor_overrides={"device_processor": {"device": device}},
        postprocessor_overrides={"device_processor": {"device": "cpu"}},
    )
    return policy, pre, post


def _build_and_load(folder: Path, cfg):
    """The policy with every weight from `folder` (strict). pi0_align and tiny exported pi0 checkpoints go through
    the training code's loader (it knows the tiny sizes); any other lerobot policy through lerobot, checked here."""
    from lerobot.policies.factory import get_policy_class

    if cfg.type == "pi0_align":
        from sam3d.train.policy.modeling_pi0_align import PI0AlignPolicy, WeightsMismatchError

        try:
            return PI0AlignPolicy.from_pretrained(folder, config=cfg)
        except WeightsMismatchError as e:
            raise CheckpointError(str(e)) from e
    if cfg.type == "pi0":
        # Built at the recorded tiny sizes when the export left `tiny_pi0.json`; every weight must load.
        from lerobot.policies.pi0.modeling_pi0 import PI0Policy

        from sam3d.train.policy.modeling_pi0_align import WeightsMismatchError, load_weights
        from sam3d.train.tiny import tiny_pi0, tiny_spec_of

        spec = tiny_spec_of(folder)
        with tiny_pi0(spec) if spec is not None else nullcontext():
            policy = PI0Policy(cfg)
        try:
            load_weights(policy, folder)
        except WeightsMismatchError:
            try:  # a checkpoint converted from openpi: lerobot's key renames (noisy, so only when needed)
                load_weights(policy, folder, fix_keys=True)
            except WeightsMismatchError as e:
                raise CheckpointError(str(e)) from e
        return policy
    from safetensors import safe_open

    policy = get_policy_class(cfg.type).from_pretrained(folder, config=cfg)
    with safe_open(folder / "model.safetensors", framework="pt") as f:
        stored = set(f.keys())
    # lerobot loads non-strictly and keeps a random value for any weight the file lacks: refuse that. A key
    # whose tensor is shared with a stored one (tied weights) is fine.
    missing = sorted(k for k in set(policy.state_dict()) - stored if not _is_tied(policy, k, stored))
    if missing:
        raise CheckpointError(
            f"{folder / 'model.safetensors'}: {len(missing)} weights of {cfg.type} are not in the "
            f"checkpoint (e.g. {missing[:3]}); it was saved from another model"
        )
    return policy


def _is_tied(policy, key: str, stored: set[str]) -> bool:
    # safetensors drops the second name of a shared tensor: accept a key whose tensor is shared with a stored one.
    sd = policy.state_dict(keep_vars=True)
    ptr = sd[key].data_ptr()
    return any(sd[k].data_ptr() == ptr for k in stored if k in sd)


class LerobotRunner:
    """Wraps a lerobot policy for LIBERO envs: numpy observations in, action chunks out, batched over envs.

    The chain is lerobot-eval's: `preprocess_observation` -> `LiberoProcessorStep` (180-degree flip to the
    datasets' orientation, 8-D state) -> the policy's preprocessor (resize to 224 with pad inside pi0,
    normalise, tokenise) -> `predict_action_chunk` -> its first `n_action_steps` actions (what `select_action`'s
    queue would execute before asking again) -> postprocessor (unnormalise). The flow noise of each query is
    drawn from the caller's per-episode generator, so an episode's actions do not depend on which other
    episodes share its batch or ran before it."""

    def __init__(self, policy, preprocessor, postprocessor, action_dim: int = 7):
        from lerobot.envs.configs import LiberoEnv as LiberoEnvConfig

        self.policy, self.pre, self.post = policy, preprocessor, postprocessor
        self.env_pre, self.env_post = LiberoEnvConfig().get_env_processors()
        self.action_dim = action_dim
        self.input_size = (
            int(policy.config.image_resolution[0]) if hasattr(policy.config, "image_resolution") else None
        )

    def act_chunks(
        self, observations: list[dict[str, Any]], instructions: list[str], rngs: list[np.random.Generator]
    ) -> list[np.ndarray]:
        """One query for B envs -> B arrays (n_action_steps, 7) of actions to execute in order."""
        from lerobot.envs.utils import preprocess_observation

        batch = preprocess_observation(_stacked(observations))
        batch["task"] = list(instructions)
        chunk = predict_chunk(self.policy, self.pre(self.env_pre(batch)), rngs)
        actions = self.env_post({"action": self.post(chunk)})["action"]
        a = actions.detach().float().cpu().numpy()
        if a.shape[-1] < self.action_dim:
            raise CheckpointError(
                f"the policy outputs {a.shape[-1]}-D actions; LIBERO needs {self.action_dim}"
            )
        return [row[:, : self.action_dim] for row in a]


def predict_chunk(policy, batch: dict[str, Any], rngs: list[np.random.Generator]):
    """B preprocessed observations -> (B, n_action_steps, action_dim) normalised actions, the flow noise of
    row b drawn from `rngs[b]`."""
    import torch

    cfg = policy.config
    noise = np.stack(
        [r.standard_normal((cfg.chunk_size, cfg.max_action_dim), dtype=np.float32) for r in rngs]
    )
    device = next(policy.parameters()).device
    with torch.inference_mode():
        chunk = policy.predict_action_chunk(batch, noise=torch.from_numpy(noise).to(device))
    return chunk[:, : cfg.n_action_steps]


def _stacked(observations: list[Any]) -> Any:
    """B observations -> one with a leading batch axis on every array leaf (a vector env's batch)."""
    first = observations[0]
    if isinstance(first, dict):
        return {k: _stacked([o[k] for o in observations]) for k in first}
    return np.stack([np.asarray(o) for o in observations])
