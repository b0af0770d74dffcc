"""`sam3d eval calvin`: CALVIN ABC->D in CALVIN's own simulator, under the official protocol.

mees/calvin's `evaluate_policy.py`, with its own pieces (`calvin_setup.py`): the chains are the first
`--chains` of `get_sequences(1000)`, run in that order (the first 500 are the "500 rollouts" the paper
reports); each starts from `get_env_state_for_initial_condition` of its initial condition, 360 env steps are
allowed per subtask, the chain stops at its first failure, and CALVIN's task oracle (`new_playtable_tasks.yaml`)
judges each subtask on the start and current info; instructions come from `new_playtable_validation.yaml`.
Metrics: the success rate of completing >= k subtasks (k = 1..5) and the average length (their sum), over the
first 500 chains and over all. The env is env D made from `calvin_env`'s own configs, or, with `--dataset`, the
one that dataset's `validation/.hydra/merged_config.yaml` describes. `--workers N` plays the chains in N
simulator processes (`calvin_chains.py`); the per-chain results are those of one.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sam3d.schemas.fileio import atomic_write
from sam3d.train.eval import calvin_setup as cs
from sam3d.train.eval.calvin_chains import CALVIN, EP_LEN, SEED, ChainJob, ChainResult
from sam3d.train.eval.policy import CheckpointError, predict_chunk
from sam3d.train.eval.results import calvin_summary, calvin_table

NUM_SEQUENCES = cs.NUM_SEQUENCES
N_COMPARE = 500
CAMERA_PREFIX = "observation.images."
STATE_KEY = "observation.state"
# robot_obs (15: tcp position, tcp euler angles, gripper width, 7 joints, gripper action) or its first 7.
STATE_DIMS = (0, 7, 15)
# Re-exported: the CLI and the tests import them from here.
CalvinUnavailable, require_calvin = cs.CalvinUnavailable, cs.require_calvin


@dataclass(frozen=True)
class CalvinEvalConfig:
    policy: Path
    out: Path
    dataset: Path | None = None  # None: env D from calvin_env's configs
    chains: int = NUM_SEQUENCES
    ep_len: int = EP_LEN
    replan: int = 5
    workers: int = 1  # simulator processes; the results do not depend on it (not in `settings`)
    device: str = "auto"
    label: str = "ours (this run)"
    progress: bool = True


def check_features(input_features: dict[str, Any], cameras: tuple[str, ...]) -> tuple[list[str], int]:
    """The policy's camera keys (each `observation.images.<CALVIN camera>`) and its state size (0, 7 or 15),
    or a `CheckpointError` naming the keys that CALVIN cannot fill."""
    env_keys = [CAMERA_PREFIX + c for c in cameras]
    images = [k for k in input_features if k.startswith(CAMERA_PREFIX) and ".empty_camera_" not in k]
    other = [k for k in input_features if not k.startswith(CAMERA_PREFIX) and k != STATE_KEY]
    unknown = [k for k in images if k not in env_keys]
    if not images or unknown or other:
        bad = unknown + other
        raise CheckpointError(
            f"the policy's inputs {sorted(input_features)} do not match CALVIN's observations: "
            + (f"{bad} have no counterpart; " if bad else "no camera input; ")
            + f"CALVIN gives the cameras {env_keys} and {STATE_KEY} (robot_obs, 15-D, or its first 7)"
        )
    state = input_features.get(STATE_KEY)
    dim = int(state.shape[0]) if state is not None else 0
    if dim not in STATE_DIMS:
        raise CheckpointError(
            f"the policy's {STATE_KEY} is {dim}-D; CALVIN gives robot_obs (15-D) or its first 7 "
            "(tcp position and euler angles, gripper width)"
        )
    return images, dim


class CalvinRunner:
    """A lerobot policy on CALVIN observations, batched over envs: camera `observation.images.rgb_static` gets
    CALVIN's `rgb_static`, and so on by name; the state is `robot_obs` (or its first 7); the 7-D relative
    action's gripper is binarised to CALVIN's -1 (close) / +1 (open). The flow noise of each query comes from
    the chain's generator (`predict_chunk`), and the chains waiting together are queried one at a time: a
    batched forward's floats depend on what else is in the batch (measured: 6e-8 on a linear layer), and
    CALVIN's 360-step rollouts are chaotic enough for that to change a chain's trajectory, so batching would
    make the results depend on `--workers`."""

    def __init__(
        self, policy, preprocessor, postprocessor, cameras: tuple[str, ...] = ("rgb_static", "rgb_gripper")
    ):
        self.policy, self.pre, self.post = policy, preprocessor, postprocessor
        self.cameras, self.state_dim = check_features(dict(policy.config.input_features), cameras)

    def act_chunks(
        self, observations: list[dict[str, Any]], instructions: list[str], rngs: list[np.random.Generator]
    ) -> list[np.ndarray]:
        return [self._act(o, t, r) for o, t, r in zip(observations, instructions, rngs, strict=True)]

    def _act(self, observation: dict[str, Any], instruction: str, rng: np.random.Generator) -> np.ndarray:
        import torch

        batch: dict[str, Any] = {"task": [instruction]}
        for key in self.cameras:
            img = np.asarray(observation["rgb_obs"][key.removeprefix(CAMERA_PREFIX)])
            batch[key] = torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255.0
        if self.state_dim:
            state = np.asarray(observation["robot_obs"][: self.state_dim], dtype=np.float32)
            batch[STATE_KEY] = torch.from_numpy(state)[None]
        actions = self.post(predict_chunk(self.policy, self.pre(batch), [rng]))
        a = actions.detach().float().cpu().numpy()[0].copy()
        if a.shape[-1] < 7:
            raise CheckpointError(f"the policy outputs {a.shape[-1]}-D actions; CALVIN needs 7")
        a = a[:, :7]
        a[:, 6] = np.where(a[:, 6] > 0, 1.0, -1.0)
        return a


def chain_jobs(cfg: CalvinEvalConfig, protocol: cs.Protocol) -> list[ChainJob]:
    seqs = cs.official_sequences(cfg.chains)
    dataset = str(Path(cfg.dataset).resolve()) if cfg.dataset else None
    return [
        ChainJob(i, state, seq, tuple(protocol.instruction(t) for t in seq), cfg.ep_len, dataset, SEED)
        for i, (state, seq) in enumerate(seqs)
    ]


def settings(cfg: CalvinEvalConfig, env_origin: str) -> dict[str, Any]:
    """What makes two runs comparable (a rerun resumes `chains.jsonl` only under the same settings)."""
    _, seq_key = cs.sequences_cache()
    return {
        "policy": str(Path(cfg.policy).resolve()),
        "env": env_origin,
        "ep_len": cfg.ep_len,
        "replan": cfg.replan,
        "seed": SEED,
        "sequences": f"calvin_agent get_sequences({NUM_SEQUENCES}), multistep_sequences.py sha256 {seq_key[:16]}",
        "calvin_env_commit": cs.CALVIN_ENV_COMMIT,
        "calvin_commit": cs.CALVIN_COMMIT,
    }


def read_journal(path: Path) -> dict[int, dict[str, Any]]:
    done: dict[int, dict[str, Any]] = {}
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut off by a kill: that chain reruns
            done[int(rec["chain"])] = rec
    return done


def run(
    cfg: CalvinEvalConfig,
    policy: Any = None,
    on_chain: Callable[[ChainResult, tuple[float, float, float]], None] | None = None,
) -> dict[str, Any]:
    """Evaluate; `policy` (anything with `act_chunks`) replaces the checkpoint's policy (tests, benchmarks);
    `on_chain(result, (start, reset_done, end))` is called as each chain finishes (monotonic times)."""
    from sam3d import console
    from sam3d.train.eval.libero_workers import run_episodes

    cs.require_calvin()
    env_cfg, env_origin = cs.env_config(cfg.dataset)
    cameras = tuple(f"rgb_{name}" for name in env_cfg.env.cameras)
    if policy is None:
        from sam3d.train.eval.policy import load_policy

        policy = CalvinRunner(
            *load_policy(cfg.policy, cfg.device, n_action_steps=cfg.replan), cameras=cameras
        )
    protocol = cs.load_protocol()
    jobs = chain_jobs(cfg, protocol)
    cfg.out.mkdir(parents=True, exist_ok=True)
    run_settings = settings(cfg, env_origin)
    settings_file = cfg.out / "settings.json"
    if settings_file.exists() and json.loads(settings_file.read_text()) != run_settings:
        raise ValueError(
            f"{settings_file}: an evaluation with other settings is already in {cfg.out}; use another --out"
        )
    atomic_write(settings_file, json.dumps(run_settings, indent=1) + "\n")
    journal = cfg.out / "chains.jsonl"
    done = read_journal(journal)
    for rec in done.values():  # the journal must be of these chains (the same official sequences)
        if rec["chain"] < len(jobs) and tuple(rec["sequence"]) != jobs[rec["chain"]].sequence:
            raise ValueError(
                f"{journal}: chain {rec['chain']} is not get_sequences' chain; use another --out"
            )
    pending = [j for j in jobs if j.chain not in done]
    finished: dict[int, ChainResult] = {}
    t0 = time.monotonic()
    with (
        console.progress(
            "CALVIN ABC->D",
            total=len(jobs),
            unit="chain",
            initial=len(jobs) - len(pending),
            enabled=cfg.progress,
        ) as bar,
        open(journal, "a") as log,
    ):
        order = iter([j.chain for j in pending])
        next_chain = [next(order, None)]

        def on_done(res: ChainResult, span: tuple[float, float, float]) -> None:
            if on_chain is not None:
                on_chain(res, span)
            # Lines go out in chain order (a chain that finishes early waits for those before it).
            finished[res.chain] = res
            while next_chain[0] is not None and next_chain[0] in finished:
                r = finished.pop(next_chain[0])
                log.write(json.dumps(r.record()) + "\n")
                log.flush()
                done[r.chain] = r.record()
                next_chain[0] = next(order, None)
            bar.advance()
            lengths = [d["completed"] for d in done.values()]
            if lengths:
                bar.update(status=f"average length {sum(lengths) / len(lengths):.2f}")

        run_episodes(pending, policy, cfg.workers, on_done=on_done, simulator=CALVIN)
    lengths = [done[j.chain]["completed"] for j in jobs]
    results = calvin_summary(lengths, N_COMPARE) | {
        "settings": run_settings | {"chains": len(jobs), "workers": cfg.workers},
        "seconds": round(time.monotonic() - t0, 1),
        "chains_sha256": hashlib.sha256(journal.read_bytes()).hexdigest(),
    }
    atomic_write(cfg.out / "results.json", json.dumps(results, indent=1) + "\n")
    atomic_write(cfg.out / "table.md", calvin_table(results, cfg.label, N_COMPARE))
    return results
