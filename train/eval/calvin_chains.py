"""The simulator side of `sam3d eval calvin`: CALVIN chains played in env D, in LIBERO's worker pool.

One chain is the generator `play_chain`, CALVIN's `evaluate_sequence` and `rollout` (evaluate_policy.py)
turned inside out: the env is reset to the chain's initial scene (`get_env_state_for_initial_condition`), and
for each of the 5 subtasks in order the start info is taken, then up to `ep_len` (360) env steps run, the
task oracle asked after every step whether *that* subtask is done (`get_task_info_for_set` on the start and
current info); the chain stops at its first failure. The generator yields an observation (with the subtask's
instruction) whenever it needs actions and is sent the next chunk: the policy is queried every `replan` steps
as lerobot's `select_action` queue would, and a new subtask starts with a fresh query (CALVIN's
`model.reset()`). `libero_workers.run_episodes` plays the chains in N spawned processes with this
`CALVIN` simulator; the policy noise of a chain comes from a generator seeded by the chain, so N workers give
the per-chain results of one.
"""

from __future__ import annotations

import functools
import hashlib
from collections.abc import Generator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sam3d.train.eval import calvin_setup as cs
from sam3d.train.eval.libero_workers import Simulator

EP_LEN = 360
SEED = 0


@dataclass(frozen=True)
class ChainJob:
    chain: int  # index in get_sequences(1000)
    initial_state: dict[str, Any]  # the chain's initial condition (led, lightbulb, slider, drawer, blocks)
    sequence: tuple[str, ...]  # its 5 subtasks, in order
    instructions: tuple[str, ...]  # new_playtable_validation.yaml's instruction of each
    ep_len: int = EP_LEN
    dataset: str | None = None  # a CALVIN dataset whose validation config makes the env; None: env D
    seed: int = SEED

    def env_key(self) -> tuple:
        # A fresh env per chain (about 1 s against >= 36 s of stepping): a reused one keeps PyBullet's solver
        # state across `reset`, so a chain's trajectory would depend on the chains its worker ran before
        # (measured: chain 1's final state differed after chain 0 from a fresh env's, same actions).
        return (self.dataset, self.chain)

    def label(self) -> str:
        return f"CALVIN chain {self.chain} ({' -> '.join(self.sequence)})"


@dataclass(frozen=True)
class ChainResult:
    chain: int
    sequence: list[str]
    completed: int  # subtasks completed in a row, 0..5
    steps: list[int]  # env steps each attempted subtask took (the last one failed, unless completed == 5)
    final_state: str  # sha256 of the final robot_obs and scene_obs (float64 bytes): same chain, same state

    def record(self) -> dict[str, Any]:
        return asdict(self)


def chain_rng(job: ChainJob) -> np.random.Generator:
    return np.random.default_rng([job.seed, job.chain])


@functools.cache
def _protocol() -> cs.Protocol:
    return cs.load_protocol()


def observation(obs: dict[str, Any], instruction: str) -> dict[str, Any]:
    """What the policy gets: uint8 camera images (CALVIN renders int64), the robot and scene states."""
    return {
        "rgb_obs": {k: np.asarray(v, dtype=np.uint8) for k, v in obs["rgb_obs"].items()},
        "robot_obs": np.asarray(obs["robot_obs"], dtype=np.float32),
        "scene_obs": np.asarray(obs["scene_obs"], dtype=np.float32),
        "instruction": instruction,
    }


def solved(oracle: Any, start_info: dict, info: dict, subtask: str) -> bool:
    return len(oracle.get_task_info_for_set(start_info, info, {subtask})) > 0


def play_chain(
    env: Any, job: ChainJob, protocol: cs.Protocol | None = None
) -> Generator[dict[str, Any], np.ndarray, ChainResult]:
    protocol = protocol or _protocol()
    robot_obs, scene_obs = protocol.state_for(job.initial_state)
    env.reset(robot_obs=robot_obs, scene_obs=scene_obs)
    steps: list[int] = []
    done = False
    for subtask, instruction in zip(job.sequence, job.instructions, strict=True):
        obs = env.get_obs()
        start_info = env.get_info()
        t, done = 0, False
        while t < job.ep_len and not done:
            actions = yield observation(obs, instruction)
            if len(actions) == 0:
                raise ValueError("the policy returned an empty action chunk")
            for action in actions:
                obs, _, _, info = env.step(np.asarray(action, dtype=np.float64))
                t += 1
                if solved(protocol.oracle, start_info, info, subtask):
                    done = True
                    break
                if t >= job.ep_len:
                    break
        steps.append(t)
        if not done:
            break
    state = env.get_state_obs()
    digest = hashlib.sha256(
        np.asarray(state["robot_obs"], np.float64).tobytes()
        + np.asarray(state["scene_obs"], np.float64).tobytes()
    ).hexdigest()
    completed = len(steps) if done else len(steps) - 1
    return ChainResult(job.chain, list(job.sequence), completed, steps, digest)


def _make_env(job: ChainJob) -> Any:
    return cs.make_env(Path(job.dataset) if job.dataset else None)


def _instruction(job: ChainJob, obs: dict[str, Any]) -> str:
    return obs["instruction"]


CALVIN = Simulator("CALVIN", _make_env, play_chain, chain_rng, _instruction)
