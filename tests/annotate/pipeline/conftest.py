"""Fixtures of the pipeline tests: small LeRobot v3 datasets written by lerobot's own writer, the tiny
preset's models built once per session, and helpers to run `sam3d annotate` and compare stores."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from pipeline_helpers import annotate


@pytest.fixture(scope="session", autouse=True)
def tiny_models_home(tmp_path_factory) -> Path:
    """The tiny preset builds its models under $SAM3D_CACHE: one session-wide folder, built once here so
    no test (and no killed child process) pays for or races on the build."""
    home = tmp_path_factory.mktemp("sam3d_cache")
    os.environ["SAM3D_CACHE"] = str(home)
    from sam3d.annotate.grounding.tiny import build_tiny
    from sam3d.annotate.pipeline.build import ensure_tiny_teacher
    from sam3d.annotate.pipeline.config import default_models_dir

    build_tiny(default_models_dir())
    ensure_tiny_teacher(default_models_dir())
    return home


@pytest.fixture(scope="session")
def small_episodes():
    """Three short episodes, one 48x64 camera; episode 2 has two subtasks (two pick-and-places)."""
    from sam3d.demo.sample import make_episode

    cams = {"observation.images.front": (48, 64)}
    return [make_episode(seed=i, n_frames=8, cameras=cams) for i in range(3)]


@pytest.fixture(scope="session")
def small_dataset(tmp_path_factory, small_episodes) -> Path:
    from sam3d.demo.sample import write_lerobot_dataset

    root = tmp_path_factory.mktemp("small") / "ds"
    write_lerobot_dataset(root, small_episodes)
    return root


@pytest.fixture(scope="session")
def two_camera_episodes():
    """Four 6-frame episodes with two cameras (a non-square 96x128 front and a square 96x96 wrist camera)."""
    from sam3d.demo.sample import make_episode

    return [make_episode(seed=i, n_frames=6) for i in range(4)]


@pytest.fixture(scope="session")
def two_camera_dataset(tmp_path_factory, two_camera_episodes) -> Path:
    from sam3d.demo.sample import write_lerobot_dataset

    root = tmp_path_factory.mktemp("twocam") / "ds"
    write_lerobot_dataset(root, two_camera_episodes)
    return root


@pytest.fixture(scope="session")
def gt_store(tmp_path_factory, two_camera_dataset, two_camera_episodes) -> Path:
    """A store over `two_camera_dataset` whose masks are the fixture's ground truth (every 4th frame
    recorded as 'no target'): what inspect's drawings are checked against."""
    from fixtures.store import write_sample_store

    root = tmp_path_factory.mktemp("gt") / "store"
    write_sample_store(root, two_camera_dataset, two_camera_episodes, dim=32, drop_target_every=4)
    return root


@pytest.fixture(scope="session")
def reference_store(tmp_path_factory, small_dataset) -> Path:
    """An uninterrupted tiny-preset run over `small_dataset` (read-only: copy before changing)."""
    out = tmp_path_factory.mktemp("ref") / "store"
    code, output = annotate(str(small_dataset), "--out", str(out), "--preset", "tiny")
    assert code == 0, output
    return out
