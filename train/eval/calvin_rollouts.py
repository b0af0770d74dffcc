"""A small dataset in CALVIN's own layout, rendered by CALVIN's simulator (env D) under a scripted policy.

Like `libero_rollouts`: real scenes, real instructions, a scripted reach-grasp-lift with noise (its
`ScriptedReach`), nothing downloaded. Window k starts from the initial scene of official chain k
(`get_env_state_for_initial_condition`) and is labelled with that chain's first subtask and one of its
phrasings from CALVIN's training annotations (`new_playtable.yaml`). Written as a CALVIN split folder,
`OUT/training/`:
- `episode_XXXXXXX.npz`, one per frame, global frame ids: `rgb_static` (200x200x3) and `rgb_gripper` (84x84x3)
  uint8, `robot_obs` (15), `scene_obs` (24), `rel_actions` (7, in [-1, 1], gripper -1 close / +1 open) and
  `actions` (7, the absolute tcp target and gripper the relative action led to), as CALVIN's recorder keeps;
- `lang_annotations/auto_lang_ann.npy`: `{"language": {"ann", "task"}, "info": {"indx", "episodes"}}` (no
  sentence embeddings: CALVIN's come from a sentence-transformers model, which is not needed here);
- `scene_info.npy` (`{"calvin_scene_D": [first, last]}`) and `ep_start_end_ids.npy` (one row per window).

    python -m sam3d.train.eval.calvin_rollouts OUT [--windows 2] [--steps 24] [--seed 0]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path

import numpy as np

from sam3d import console
from sam3d.train.eval import calvin_setup as cs
from sam3d.train.eval.libero_rollouts import ScriptedReach

SPLIT = "training"
SCENE = "calvin_scene_D"


def training_annotations() -> dict[str, list[str]]:
    from omegaconf import OmegaConf

    ann = OmegaConf.load(cs.calvin_agent_conf() / "annotations" / "new_playtable.yaml")
    return {str(k): [str(t) for t in v] for k, v in ann.items()}


def write_rollouts(
    out: str | Path,
    windows: int = 2,
    steps: int = 24,
    seed: int = 0,
    progress: bool = True,
    truth: bool = False,
) -> Path:
    """Roll out `windows` language windows of `steps` frames in env D; returns the split folder written.
    `truth`: the simulator's truth beside it too (`calvin_truth`: SPLIT/sim_truth/)."""
    out = Path(out)
    if out.exists():
        raise FileExistsError(f"{out} already exists; choose a new folder for the dataset")
    protocol = cs.load_protocol()
    phrasings = training_annotations()
    chains = cs.official_sequences(windows)
    recorder = None
    if truth:
        from sam3d.train.eval.calvin_truth import TruthRecorder

        recorder = TruthRecorder(protocol.oracle)
    # Written in a temporary folder beside OUT and renamed onto it when complete: no half-written dataset.
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp_root = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    split = tmp_root / SPLIT
    try:
        (split / "lang_annotations").mkdir(parents=True)
        env = cs.make_env()
        try:
            with console.progress(
                "rolling out CALVIN env D", total=windows * steps, unit="frame", enabled=progress
            ) as bar:
                indx = [
                    _window(
                        env, protocol, split, k * steps, steps, state, seed * 1000 + k, bar, recorder, seq[0]
                    )
                    for k, (state, seq) in enumerate(chains)
                ]
        finally:
            env.close()
        tasks = [sequence[0] for _, sequence in chains]
        anns = [phrasings[t][k % len(phrasings[t])] for k, t in enumerate(tasks)]
        lang = {"language": {"ann": anns, "task": tasks}, "info": {"indx": indx, "episodes": []}}
        np.save(split / "lang_annotations" / "auto_lang_ann.npy", lang, allow_pickle=True)
        np.save(split / "scene_info.npy", {SCENE: [0, windows * steps - 1]}, allow_pickle=True)
        np.save(split / "ep_start_end_ids.npy", np.asarray(indx, dtype=np.int64))
        if recorder is not None:
            recorder.write(split, anns)
        tmp_root.rename(out)
    except BaseException:
        shutil.rmtree(tmp_root, ignore_errors=True)
        raise
    return out / SPLIT


def _window(
    env, protocol, split: Path, first: int, steps: int, state: dict, seed: int, bar, recorder=None, task=""
) -> tuple[int, int]:
    """Frames `first`.. of one window from the initial scene `state`; returns (first, last) frame ids."""
    robot_obs, scene_obs = protocol.state_for(state)
    obs = env.reset(robot_obs=robot_obs, scene_obs=scene_obs)
    script = ScriptedReach(steps, seed=seed)
    if recorder is not None:
        recorder.begin(env, task)
    for t in range(steps):
        if recorder is not None:  # before the step: the scene and cameras as `obs` saw them
            recorder.frame(env, t)
        rel = script.action(t).astype(np.float64)
        rel[6] = -1.0 if rel[6] > 0 else 1.0  # LIBERO's +1 closes the gripper; CALVIN's -1 does
        nxt, _, _, _ = env.step(rel)
        robot = env.robot
        absolute = np.concatenate([robot.target_pos, robot.target_orn, [robot.gripper_action]])
        np.savez_compressed(
            split / f"episode_{first + t:07d}.npz",
            rgb_static=np.asarray(obs["rgb_obs"]["rgb_static"], np.uint8),  # CALVIN renders int64
            rgb_gripper=np.asarray(obs["rgb_obs"]["rgb_gripper"], np.uint8),
            robot_obs=np.asarray(obs["robot_obs"], np.float64),
            scene_obs=np.asarray(obs["scene_obs"], np.float64),
            rel_actions=rel,
            actions=absolute.astype(np.float64),
        )
        obs = nxt
        bar.advance()
    return (first, first + steps - 1)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description="Write a small CALVIN-layout dataset from env D rollouts.")
    p.add_argument(
        "out", type=Path, help="dataset folder to create (must not exist); the split is OUT/training"
    )
    p.add_argument("--windows", type=int, default=2, help="language windows (window k starts as chain k)")
    p.add_argument("--steps", type=int, default=24, help="frames per window")
    p.add_argument("--seed", type=int, default=0, help="seed of the scripted policy's noise")
    a = p.parse_args(argv)
    log = a.out.parent / f"{a.out.name}.rollouts.log"
    try:
        with console.library_log(log):
            split = write_rollouts(a.out, a.windows, a.steps, a.seed)
    except (cs.CalvinUnavailable, FileExistsError, ValueError) as e:
        raise SystemExit(f"error: {e}") from e
    console.result(
        f"wrote {a.windows} windows, {a.windows * a.steps} frames to {split} (library output {log})"
    )


if __name__ == "__main__":
    main()
