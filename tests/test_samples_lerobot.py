"""The LeRobot fixture opens with lerobot's own reader and holds what was written."""

import numpy as np


def test_lerobot_fixture_reads_back(lerobot_dataset_root, synthetic_episodes):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset("sam3d/synthetic", root=lerobot_dataset_root, video_backend="pyav")
    assert ds.meta.total_episodes == len(synthetic_episodes)
    assert ds.meta.total_frames == sum(e.length for e in synthetic_episodes)
    assert ds.meta.total_tasks == len({e.instruction for e in synthetic_episodes})
    assert list(ds.meta.video_keys) == list(synthetic_episodes[0].frames)
    ep = synthetic_episodes[1]
    start = synthetic_episodes[0].length
    item = ds[start + 5]
    assert int(item["episode_index"]) == 1 and int(item["frame_index"]) == 5
    assert item["task"] == ep.instruction
    np.testing.assert_allclose(item["observation.state"].numpy(), ep.state[5], atol=1e-6)
    for key, vid in ep.frames.items():
        img = (item[key].permute(1, 2, 0).numpy() * 255).round()
        # Lossy AV1: the decoded frame is close to the source, and the red cube stays red.
        assert np.abs(img - vid[5]).mean() < 8.0
