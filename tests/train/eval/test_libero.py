"""LIBERO evaluation: the real simulator, a real (tiny) checkpoint, the protocol's bookkeeping and outputs."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from sam3d.train.eval.results import EpisodeJournal, EpisodeResult, libero_table, summarise

LIBERO_SUITE, LIBERO_TASK, ROLLOUT_STEPS = "libero_spatial", 0, 6  # as the fixtures in conftest.py


def test_rollout_dataset_has_the_libero_layout(libero_rollouts, libero_eval_run):
    """The simulator-made dataset looks like `lerobot/libero`: two 256 px cameras, 8-D state, 7-D action, the
    task's real instruction, 10 fps, images in the datasets' (rotated) orientation."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from sam3d.train.eval import libero_env as le

    ds = LeRobotDataset("x", root=libero_rollouts, video_backend="pyav")
    assert ds.meta.fps == 10 and ds.meta.total_episodes == 1 and ds.meta.total_frames == ROLLOUT_STEPS
    assert ds.meta.camera_keys == ["observation.images.image", "observation.images.image2"]
    assert ds.meta.features["observation.state"]["shape"] == (8,)
    assert ds.meta.features["action"]["shape"] == (7,)
    task = le.suite_tasks(LIBERO_SUITE)[LIBERO_TASK]
    assert list(ds.meta.tasks.index) == [task.instruction]
    first = ds[0]
    assert first["observation.images.image"].shape == (3, 256, 256)
    state = first["observation.state"].numpy()
    # Gripper fingers open symmetrically at the start (about +-0.04 m); the end effector is above the table.
    assert state[6] > 0.01 and state[7] < -0.01 and state[2] > 0.5
    actions = np.stack([ds[i]["action"].numpy() for i in range(len(ds))])
    assert np.all(np.abs(actions) <= 1.0) and actions[:, 6].min() == -1.0
    # Both start from fixed initial state 0 (seed 7, 10 wait steps), so the evaluation's first raw simulator
    # frame is the dataset's first frame before the 180-degree rotation (up to the lossy video codec).
    sim = libero_eval_run[2].observations[0]["pixels"]["image"].astype(np.float32) / 255
    np.testing.assert_allclose(state, le.robot_state(libero_eval_run[2].observations[0]), atol=1e-5)
    stored = first["observation.images.image"].permute(1, 2, 0).numpy()
    assert np.abs(stored - sim[::-1, ::-1]).mean() < 0.03 < np.abs(stored - sim).mean()


def test_eval_runs_a_real_libero_task_and_writes_json_table_video(libero_eval_run):
    """A tiny trained pi0 in the real simulator: a few policy steps on libero_spatial task 0, then the JSON,
    the Table-1 markdown and a video; a rerun resumes from the journal without rolling out again."""
    import av

    from sam3d.train.eval.libero import run

    cfg, results, spy = libero_eval_run
    out = cfg.out
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk == results
    suite = on_disk["suites"][LIBERO_SUITE]
    assert len(suite["tasks"]) == 1
    ep = suite["tasks"][0]["episodes"][0]
    assert suite["trials"] == 2 and [e["init_state"] for e in suite["tasks"][0]["episodes"]] == [0, 1]
    assert ep["init_state"] == 0 and (ep["steps"] == 7 or ep["success"])
    assert len(spy.actions) == 5 * spy.chunks >= ep["steps"]
    assert on_disk["settings"]["full_protocol"] is False and on_disk["settings"]["replan_steps"] == 5
    assert on_disk["settings"]["input_size"] == 224
    assert len(on_disk["settings"]["policy_sha256"]) == 64
    table = (out / "table.md").read_text()
    assert "| SAM3D-VLA (paper) | 99.2 | 99.7 | 99.1 | 98.4 | 99.1 |" in table
    assert "| pi0 (paper) | 96.8 | 98.8 | 95.8 | 85.2 | 94.2 |" in table
    assert "Not the paper's protocol" in table
    assert "pick up the black bowl between the plate and the ramekin" in table
    with av.open(str(out / ep["video"])) as c:
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    assert len(frames) == ep["steps"] + 1 and frames[0].shape == (256, 512, 3)
    # A recorded episode renders every step (the others only those the policy reads): no blank frame.
    assert all(f[:, :256].std() > 10 and f[:, 256:].std() > 10 for f in frames)
    # Resume: everything is in the journal, so no env is made, the policy is not asked, the results are the same.
    journal_before = (out / "episodes.jsonl").read_text()
    n_obs = len(spy.observations)
    assert run(cfg, policy=spy) == results
    assert (out / "episodes.jsonl").read_text() == journal_before and len(spy.observations) == n_obs


def test_two_workers_give_the_results_of_one(libero_eval_run, tmp_path):
    """`--workers 2`: two simulator processes, the policy batched over them in this process. Same per-trial
    results and the same actions for each trial as `--workers 1` (same initial state, seed and noise rule);
    the journal, table and video as with one worker."""
    from dataclasses import replace

    from sam3d.train.eval.libero import run
    from sam3d.train.eval.policy import LerobotRunner, load_policy

    cfg1, results1, spy1 = libero_eval_run
    cfg2 = replace(cfg1, out=tmp_path / "eval", workers=2)
    spy2 = type(spy1)(LerobotRunner(*load_policy(cfg1.policy, "cpu", n_action_steps=cfg1.replan_steps)))
    results2 = run(cfg2, policy=spy2)
    assert results2 == results1  # per trial: success, steps, video name; the settings; the table's numbers
    assert (cfg2.out / "table.md").read_text() == (cfg1.out / "table.md").read_text()
    lines = lambda p: sorted((p / "episodes.jsonl").read_text().splitlines())  # noqa: E731
    assert lines(cfg2.out) == lines(cfg1.out)
    assert (cfg2.out / results2["suites"][LIBERO_SUITE]["tasks"][0]["episodes"][0]["video"]).stat().st_size
    first, second = spy1.episodes(), spy2.episodes()
    assert len(first) == 2 and first.keys() == second.keys()  # the same two initial states
    # The actions agree to float noise, not bit for bit: the policy's batch of two sums in another order than
    # its batch of one, and the closed loop carries that 1e-7 through the simulator (measured: up to 1.5e-5).
    for key, actions in first.items():
        np.testing.assert_allclose(second[key], actions, rtol=1e-3, atol=1e-4)
    assert max(spy2.batches) <= 2 and sum(spy2.batches) == sum(spy1.batches)


def test_lerobot_runner_feeds_the_policy_what_it_was_trained_on(libero_eval_run):
    """The eval chain's batch for the policy: 8-D state from the sim's robot state, both cameras flipped into
    the datasets' orientation; one predicted chunk serves 5 steps (openpi's replanning)."""
    from lerobot.envs.utils import preprocess_observation

    from sam3d.train.eval import libero_env as le
    from sam3d.train.eval.policy import _stacked

    _, _, spy = libero_eval_run
    obs = spy.observations[0]
    batch = spy.runner.env_pre(preprocess_observation(_stacked([obs])) | {"task": ["x"]})
    np.testing.assert_allclose(
        batch["observation.state"][0].numpy(), le.robot_state(obs), rtol=1e-5, atol=1e-6
    )
    for key in ("image", "image2"):
        img = batch[f"observation.images.{key}"][0].permute(1, 2, 0).numpy()
        np.testing.assert_allclose(img, le.dataset_view(obs["pixels"][key]) / 255.0, atol=1e-6)
    assert spy.chunks == 4 and spy.batches == [1, 1, 1, 1]  # per trial of 7 steps: a chunk at step 1 and 6
    # Trial 1 has no video, so its mid-chunk steps are not rendered; every image the policy got was.
    assert all(o["pixels"][k].std() > 10 for o in spy.observations for k in ("image", "image2"))
    assert all(a.shape == (7,) and np.isfinite(a).all() for a in spy.actions)
    assert not np.array_equal(spy.actions[0], spy.actions[5])


def test_journal_refuses_a_run_with_other_settings(tmp_path):
    j = EpisodeJournal(tmp_path / "episodes.jsonl", {"trials_per_task": 1})
    j.append(EpisodeResult("libero_goal", 0, 0, True, 12))
    # A line cut off by a kill is dropped; the finished episode is kept.
    with open(tmp_path / "episodes.jsonl", "a") as f:
        f.write('{"suite": "libero_goal", "task_id": 0, "init_st')
    again = EpisodeJournal(tmp_path / "episodes.jsonl", {"trials_per_task": 1})
    assert list(again.done) == [("libero_goal", 0, 0)]
    with pytest.raises(ValueError, match="other settings.*trials_per_task"):
        EpisodeJournal(tmp_path / "episodes.jsonl", {"trials_per_task": 50})


def test_table_has_table1_layout_and_average_over_all_four_suites():
    tasks = {
        s: [(t, f"task{t}", f"do thing {t}") for t in range(2)]
        for s in ("libero_spatial", "libero_object", "libero_goal", "libero_10")
    }
    # spatial 4/4, object 3/4, goal 2/4, long 1/4
    eps = []
    for s, wins in zip(tasks, (4, 3, 2, 1), strict=True):
        for k in range(4):
            eps.append(EpisodeResult(s, k % 2, k // 2, k < wins, 10))
    res = summarise(eps, tasks, {"full_protocol": True, "policy": "p"})
    assert res["suites"]["libero_object"]["success_rate"] == 0.75
    assert res["average_success_rate"] == pytest.approx(0.625)
    table = libero_table(res, label="ours")
    lines = table.splitlines()
    assert lines[2] == "| Method | Spatial | Object | Goal | Long | Avg. |"
    assert "| **ours** | 100.0 | 75.0 | 50.0 | 25.0 | 62.5 |" in lines
    assert "Not the paper's protocol" not in table
    # Only some suites run: no average in the table.
    part = summarise(eps[:4], {"libero_spatial": tasks["libero_spatial"]}, {"full_protocol": False})
    assert "| **ours (this run)** | 100.0 | - | - | - | - |" in libero_table(part)


def test_cli_bad_suite_and_missing_checkpoint_are_clear_errors(tmp_path):
    from sam3d.cli import app

    runner = CliRunner()
    r = runner.invoke(app, ["eval", "libero", "--policy", str(tmp_path), "--suite", "long"])
    assert r.exit_code == 2 and "--suite 'long'" in r.output
    r = runner.invoke(
        app,
        [
            "eval",
            "libero",
            "--policy",
            str(tmp_path / "nope"),
            "--suite",
            "goal",
            "--trials",
            "1",
            "--out",
            str(tmp_path / "o"),
        ],
    )
    assert r.exit_code == 2 and "no such checkpoint folder" in r.output
    assert not (tmp_path / "o" / "results.json").exists()


def test_load_policy_reads_exports_and_training_runs_strictly(tiny_libero_policy, tmp_path):
    """The two checkpoint kinds eval takes: a `sam3d train` run (pi0_align) and its `sam3d export` (plain pi0,
    tiny sizes from its sidecar) hold the same pi0 weights; a checkpoint with a weight missing is refused."""
    import torch
    from safetensors.torch import load_file, save_file

    from sam3d.train.eval.policy import CheckpointError, load_policy
    from sam3d.train.export import ExportConfig
    from sam3d.train.export import run as export

    plain_dir = export(ExportConfig(checkpoint=str(tiny_libero_policy), out=str(tmp_path / "plain")))
    aligned, pre_a, _ = load_policy(tiny_libero_policy, "cpu")
    plain, pre_p, _ = load_policy(plain_dir, "cpu", n_action_steps=5)
    assert (
        aligned.config.type == "pi0_align" and plain.config.type == "pi0" and plain.config.n_action_steps == 5
    )
    sd_a = {k: v for k, v in aligned.state_dict().items() if not k.startswith("align_projector.")}
    sd_p = plain.state_dict()
    assert sd_a.keys() == sd_p.keys() and all(torch.equal(sd_a[k], sd_p[k]) for k in sd_p)
    sample = {
        "observation.state": torch.zeros(1, 8),
        "task": ["pick up the black bowl"],
        "observation.images.image": torch.rand(1, 3, 256, 256),
        "observation.images.image2": torch.rand(1, 3, 256, 256),
    }
    ta, tp = pre_a(dict(sample)), pre_p(dict(sample))
    assert torch.equal(ta["observation.language.tokens"], tp["observation.language.tokens"])

    broken = tmp_path / "broken"
    shutil.copytree(plain_dir, broken)
    weights = load_file(str(broken / "model.safetensors"))
    weights.pop(next(k for k in weights if "action_out_proj" in k))
    save_file(weights, str(broken / "model.safetensors"))
    with pytest.raises(CheckpointError, match="missing"):
        load_policy(broken, "cpu")
