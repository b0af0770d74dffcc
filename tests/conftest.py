"""Session fixtures: real-format datasets written by the real libraries, and the test tiers."""

from __future__ import annotations

import os

# Nothing may reach a model or dataset hub from the tests (set before lerobot/transformers import).
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
os.environ.setdefault("USE_HUB_KERNELS", "0")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

PROJECT_ROOT = Path(__file__).resolve().parents[1]
SHARED_SAMPLES = PROJECT_ROOT.parent / "shared" / "samples"


def pytest_addoption(parser):
    parser.addoption("--run-slow", action="store_true", help="run tests marked slow (long CPU runs)")


def pytest_collection_modifyitems(config, items):
    import torch

    skip_slow = pytest.mark.skip(reason="slow tier: long CPU run; use --run-slow (make test-all)")
    skip_gpu = pytest.mark.skip(reason="gpu tier: needs a CUDA GPU, none present")
    for item in items:
        if "slow" in item.keywords and not config.getoption("--run-slow"):
            item.add_marker(skip_slow)
        if "gpu" in item.keywords and not torch.cuda.is_available():
            item.add_marker(skip_gpu)


@pytest.fixture(scope="session")
def shared_samples() -> Path:
    """`../shared/samples/` beside the project (real files from other projects). A user's clone has none."""
    if not SHARED_SAMPLES.is_dir():
        pytest.skip(f"real sample files not present at {SHARED_SAMPLES} (only in the development checkout)")
    return SHARED_SAMPLES


@pytest.fixture(scope="session")
def synthetic_episodes():
    """Four scripted pick-and-place episodes (two cameras, one of them non-square) with ground truth."""
    from sam3d.demo.sample import make_episode

    return [make_episode(seed=i, n_frames=30) for i in range(4)]


@pytest.fixture(scope="session")
def lerobot_dataset_root(tmp_path_factory, synthetic_episodes) -> Path:
    """A LeRobot v3 dataset of `synthetic_episodes`, written by lerobot's own writer (AV1 videos, 2 cameras,
    state, action, 4 tasks). Read-only for tests: copy it before changing anything."""
    from sam3d.demo.sample import write_lerobot_dataset

    root = tmp_path_factory.mktemp("lerobot") / "synthetic"
    write_lerobot_dataset(root, synthetic_episodes)
    return root


# --- Bag / MCAP / CALVIN fixtures (ingest) -------------------------------------------------------------
# The same synthetic episodes on three cameras (rgb8, bgr8 and JPEG in the ROS bags; JPEG protobuf, raw
# protobuf and PNG JSON in the plain MCAP), written by rosbags / mcap / numpy in the real layouts. Read-only.


@pytest.fixture(scope="session")
def bag_episodes():
    """Two synthetic episodes of 20 frames at 10 fps, three cameras (see `fixtures.bags`)."""
    from fixtures.bags import make_episodes

    return make_episodes(n_episodes=2, n_frames=20)


@pytest.fixture(scope="session")
def ros2_sqlite_bag(tmp_path_factory, bag_episodes):
    """A ROS 2 bag folder in sqlite3 storage (`BagFixture`): Image rgb8/bgr8, CompressedImage JPEG,
    JointState, Float32MultiArray action, String instruction."""
    from fixtures.bags import write_ros2_bag

    return write_ros2_bag(tmp_path_factory.mktemp("ros2_sqlite") / "bag", bag_episodes, storage="sqlite3")


@pytest.fixture(scope="session")
def ros2_mcap_bag(tmp_path_factory, bag_episodes):
    """The same ROS 2 bag in MCAP storage (`BagFixture`; the .mcap file is `path / "bag.mcap"`)."""
    from fixtures.bags import write_ros2_bag

    return write_ros2_bag(tmp_path_factory.mktemp("ros2_mcap") / "bag", bag_episodes, storage="mcap")


@pytest.fixture(scope="session")
def ros1_bag(tmp_path_factory, bag_episodes):
    """The same recording as a ROS 1 `.bag` (`BagFixture`)."""
    from fixtures.bags import write_ros1_bag

    return write_ros1_bag(tmp_path_factory.mktemp("ros1") / "episodes.bag", bag_episodes)


@pytest.fixture(scope="session")
def foxglove_mcap(tmp_path_factory, bag_episodes):
    """A plain MCAP (no ROS profile, `BagFixture`): protobuf foxglove.CompressedImage (JPEG) and RawImage
    (rgb8), a JSON foxglove.CompressedImage (PNG) and JSON-schema state/action/instruction channels."""
    from fixtures.bags import write_foxglove_mcap

    return write_foxglove_mcap(tmp_path_factory.mktemp("mcap") / "episodes.mcap", bag_episodes)


@pytest.fixture(scope="session")
def calvin_split(tmp_path_factory):
    """A CALVIN split folder in the raw layout: (root, synthetic episodes, language windows)."""
    from fixtures.calvin import make_calvin_episodes, write_calvin_split

    episodes = make_calvin_episodes(n_episodes=2, n_frames=12)
    root = tmp_path_factory.mktemp("calvin") / "training"
    return root, episodes, write_calvin_split(root, episodes)


@pytest.fixture(scope="session")
def sample_store(tmp_path_factory, lerobot_dataset_root, synthetic_episodes) -> Path:
    """A complete feature store over `lerobot_dataset_root` (2 cameras, 224 px / 16x16 grid, D_T = 64, fp16
    tokens from ground-truth masks and a colour teacher; every 7th frame has no target). Read-only."""
    from fixtures.store import write_sample_store

    root = tmp_path_factory.mktemp("store") / "features"
    write_sample_store(root, lerobot_dataset_root, synthetic_episodes, dim=64)
    return root
