"""`sam3d eval calvin`: CALVIN ABC->D with the official protocol (mees/calvin `evaluate_policy.py`).

1000 chains of 5 language subtasks from `get_sequences(1000)` (deterministic; the first 500 are exactly the
"500 rollouts" the paper and ReconVLA report), each chain reset to its initial scene state, 360 env steps
allowed per subtask, the chain stopping at its first failure; a subtask succeeds when CALVIN's task oracle
sees it done. Metrics: success rate of completing >= k subtasks (k = 1..5) and the average length (their sum).

CALVIN is not on PyPI. It needs the `calvin_env` simulator and the `calvin_agent` package of the CALVIN
repository, whose evaluation utilities (the sequences, the initial scene states, the task oracle and the
validation instructions) are used here as they are, so the protocol is exactly the official one. See the
docs/eval.md ("CALVIN ABC->D") for the install.
"""

from __future__ import annotations

import importlib.util
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from sam3d.errors import UnavailableError
from sam3d.schemas.fileio import atomic_write
from sam3d.train.eval.results import calvin_summary, calvin_table

EP_LEN = 360
NUM_SEQUENCES = 1000
N_COMPARE = 500

INSTALL_HINT = (
    "CALVIN is not on PyPI: clone it with its submodules (`git clone --recurse-submodules "
    "https://github.com/mees/calvin`), run its `install.sh` in this environment (it installs `calvin_env` with "
    "tacto, and `calvin_models`), and download the ABC->D split (`cd calvin/dataset && sh download_data.sh ABC`); "
    "then `sam3d eval calvin --policy CKPT --dataset calvin/dataset/task_ABC_D`"
)


class CalvinUnavailable(UnavailableError, RuntimeError):
    """CALVIN's simulator or evaluation package is not installed."""


def require_calvin() -> None:
    missing = [m for m in ("calvin_env", "calvin_agent") if importlib.util.find_spec(m) is None]
    if missing:
        raise CalvinUnavailable(f"{' and '.join(missing)} not installed; {INSTALL_HINT}")


@dataclass(frozen=True)
class CalvinEvalConfig:
    policy: Path
    dataset: Path
    out: Path
    chains: int = NUM_SEQUENCES
    ep_len: int = EP_LEN
    replan: int = 5
    device: str = "auto"
    label: str = "ours (this run)"
    progress: bool = True


class Env(Protocol):
    def reset(self, robot_obs: Any = None, scene_obs: Any = None) -> Any: ...
    def get_obs(self) -> dict: ...
    def get_info(self) -> dict: ...
    def step(self, action: Any) -> tuple[dict, float, bool, dict]: ...


class Policy(Protocol):
    def reset(self) -> None: ...
    def act(self, obs: dict, instruction: str) -> np.ndarray: ...


def evaluate_chain(
    env: Env,
    policy: Policy,
    oracle: Any,
    initial_state: Any,
    sequence: list[str],
    annotations: Any,
    state_for: Any,
    ep_len: int = EP_LEN,
) -> int:
    """Number of subtasks of `sequence` completed in a row (0..5), as CALVIN's `evaluate_sequence`."""
    robot_obs, scene_obs = state_for(initial_state)
    env.reset(robot_obs=robot_obs, scene_obs=scene_obs)
    done = 0
    for subtask in sequence:
        if not rollout_subtask(env, policy, oracle, subtask, annotations[subtask][0], ep_len):
            break
        done += 1
    return done


def rollout_subtask(
    env: Env, policy: Policy, oracle: Any, subtask: str, instruction: str, ep_len: int
) -> bool:
    obs = env.get_obs()
    policy.reset()
    start_info = env.get_info()
    for _ in range(ep_len):
        obs, _, _, info = env.step(policy.act(obs, instruction))
        if len(oracle.get_task_info_for_set(start_info, info, {subtask})) > 0:
            return True
    return False


class CalvinRunner:
    """A lerobot policy on CALVIN observations: `rgb_static` -> the policy's first camera, `rgb_gripper` -> its
    second; state = `robot_obs` (15-D) or its 7-D end-effector pose + gripper width, whichever the policy was
    trained with; the 7-D relative action's gripper is binarised to CALVIN's -1 (close) / +1 (open)."""

    def __init__(self, policy, preprocessor, postprocessor):
        self.policy, self.pre, self.post = policy, preprocessor, postprocessor
        cfg = policy.config
        self.cameras = [k for k in cfg.image_features if ".empty_camera_" not in k]
        if not self.cameras:
            raise ValueError("the policy has no camera inputs")
        state = cfg.robot_state_feature
        self.state_dim = state.shape[0] if state is not None else 0
        if self.state_dim not in (0, 7, 15):
            raise ValueError(
                f"the policy's state is {self.state_dim}-D; CALVIN gives robot_obs (15) or its "
                "7-D pose + gripper width"
            )

    def reset(self) -> None:
        self.policy.reset()

    def act(self, obs: dict, instruction: str) -> np.ndarray:
        import torch

        batch: dict[str, Any] = {}
        for key, name in zip(self.cameras, ("rgb_static", "rgb_gripper"), strict=False):
            img = (
                torch.from_numpy(np.ascontiguousarray(obs["rgb_obs"][name])).permute(2, 0, 1).float() / 255.0
            )
            batch[key] = img[None]
        robot = np.asarray(obs["robot_obs"], dtype=np.float32)
        if self.state_dim:
            state = robot if self.state_dim == 15 else robot[[0, 1, 2, 3, 4, 5, 6]]
            batch["observation.state"] = torch.from_numpy(state)[None]
        batch["task"] = [instruction]
        with torch.inference_mode():
            action = self.post(self.policy.select_action(self.pre(batch)))
        a = action.detach().float().cpu().numpy().reshape(-1)[:7].copy()
        a[6] = 1.0 if a[6] > 0 else -1.0
        return a


def load_protocol():
    """CALVIN's own evaluation pieces: (sequences, initial-state function, task oracle, instructions)."""
    require_calvin()
    import calvin_agent
    import hydra
    from calvin_agent.evaluation.multistep_sequences import get_sequences
    from calvin_agent.evaluation.utils import get_env_state_for_initial_condition
    from omegaconf import OmegaConf

    conf = Path(calvin_agent.__file__).resolve().parents[1] / "conf"
    oracle = hydra.utils.instantiate(
        OmegaConf.load(conf / "callbacks/rollout/tasks/new_playtable_tasks.yaml")
    )
    annotations = OmegaConf.load(conf / "annotations/new_playtable_validation.yaml")
    return get_sequences(NUM_SEQUENCES), get_env_state_for_initial_condition, oracle, annotations


def run(cfg: CalvinEvalConfig) -> dict[str, Any]:
    require_calvin()
    if not (cfg.dataset / "validation").is_dir():
        raise FileNotFoundError(f"{cfg.dataset}: no validation/ folder; pass the task_ABC_D dataset folder")
    from calvin_env.envs.play_table_env import get_env

    from sam3d import console
    from sam3d.train.eval.policy import load_policy

    sequences, state_for, oracle, annotations = load_protocol()
    policy = CalvinRunner(*load_policy(cfg.policy, cfg.device, n_action_steps=cfg.replan))
    env = get_env(cfg.dataset / "validation", show_gui=False)
    cfg.out.mkdir(parents=True, exist_ok=True)
    settings = {
        "policy": str(cfg.policy.resolve()),
        "dataset": str(cfg.dataset.resolve()),
        "ep_len": cfg.ep_len,
        "replan": cfg.replan,
    }
    # A rerun resumes the chains in `chains.jsonl` only under the same settings (no mixing of two protocols).
    settings_file = cfg.out / "settings.json"
    if settings_file.exists() and json.loads(settings_file.read_text()) != settings:
        raise ValueError(
            f"{settings_file}: an evaluation with other settings is already in {cfg.out}; use another --out"
        )
    atomic_write(settings_file, json.dumps(settings, indent=1) + "\n")
    journal = cfg.out / "chains.jsonl"
    done: dict[int, int] = {}
    if journal.exists():
        for line in journal.read_text().splitlines():
            if line.strip():
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    continue  # a line cut off by a kill: that chain reruns
                done[rec["chain"]] = rec["completed"]
    resumed = len([c for c in done if c < cfg.chains])
    with (
        console.progress(
            "CALVIN ABC->D", total=cfg.chains, unit="chain", initial=resumed, enabled=cfg.progress
        ) as bar,
        open(journal, "a") as log,
    ):
        for i, (initial_state, sequence) in enumerate(sequences[: cfg.chains]):
            if i in done:
                continue
            n = evaluate_chain(
                env, policy, oracle, initial_state, list(sequence), annotations, state_for, cfg.ep_len
            )
            done[i] = n
            log.write(json.dumps({"chain": i, "sequence": list(sequence), "completed": n}) + "\n")
            log.flush()
            bar.advance()
            bar.update(status=f"average length {sum(done.values()) / len(done):.2f}")
    lengths = [done[i] for i in range(cfg.chains)]
    results = calvin_summary(lengths, N_COMPARE) | {
        "settings": {
            "policy": str(cfg.policy),
            "ep_len": cfg.ep_len,
            "chains": cfg.chains,
            "replan": cfg.replan,
        }
    }
    atomic_write(cfg.out / "results.json", json.dumps(results, indent=1) + "\n")
    atomic_write(cfg.out / "table.md", calvin_table(results, cfg.label, N_COMPARE))
    return results
