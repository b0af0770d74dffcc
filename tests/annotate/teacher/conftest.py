"""Fixtures of the teacher tests: a tiny random-weight teacher (the real timm architecture at the real
518 px / 37 x 37 geometry, 2 blocks of width 64) written to disk and loaded back through `load_teacher`."""

from __future__ import annotations

import numpy as np
import pytest


@pytest.fixture(scope="session")
def tiny_teacher_dir(tmp_path_factory):
    from sam3d.annotate.teacher import write_random_teacher

    return write_random_teacher(tmp_path_factory.mktemp("teacher") / "tiny", "tiny", seed=0)


@pytest.fixture(scope="session")
def tiny_teacher(tiny_teacher_dir):
    import torch

    from sam3d.annotate.teacher import load_teacher

    torch.manual_seed(0)
    return load_teacher(tiny_teacher_dir)


@pytest.fixture(scope="session")
def scene():
    """A short synthetic episode with a non-square (96x128) and a square (96x96) camera, and a third
    square camera at 256x256 (LIBERO's size), with ground-truth target masks."""
    from sam3d.demo.sample import make_episode

    cams = {
        "observation.images.front": (96, 128),
        "observation.images.wrist": (96, 96),
        "observation.images.libero": (256, 256),
    }
    return make_episode(seed=2, n_frames=4, cameras=cams)


def scene_batch(ep, cameras=None, frames=None):
    """(frames, pixel masks, token masks `B L`, camera of each) over the episode's (frame, camera) pairs."""
    from sam3d.schemas.grid import token_mask
    from sam3d.schemas.manifest import StudentGrid, TokenMaskRule

    grid, rule = StudentGrid(), TokenMaskRule()
    cams = cameras or list(ep.frames)
    out_f, out_m, out_t, out_c = [], [], [], []
    for t in frames if frames is not None else range(ep.length):
        target = ep.target_of_frame(t)
        for cam in cams:
            m = ep.masks[cam][target][t]
            out_f.append(ep.frames[cam][t])
            out_m.append(m)
            out_t.append(token_mask(m, grid, rule))
            out_c.append(cam)
    return out_f, out_m, np.stack(out_t), out_c


@pytest.fixture(scope="session")
def batch_of():
    """`batch_of(episode, cameras=None, frames=None)` -> (frames, masks, token masks, cameras)."""
    return scene_batch
