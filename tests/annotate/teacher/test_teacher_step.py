"""The teacher step over a real LeRobot v3 episode (written by lerobot, decoded by the ingest source),
into a store written by the real StoreWriter, verified by `sam3d verify`'s checker."""

from __future__ import annotations

import numpy as np
import pytest

from sam3d.annotate.teacher import TargetConfig, TeacherInputError, TeacherStep
from sam3d.schemas import codec
from sam3d.schemas.grid import token_mask
from sam3d.schemas.manifest import Manifest, SourceRef, StudentGrid, TokenMaskRule
from sam3d.schemas.records import EpisodeSubtasks, Subtask
from sam3d.schemas.store import StoreReader, StoreWriter
from sam3d.schemas.verify import verify_store

GRID, RULE = StudentGrid(), TokenMaskRule()


class Recording:
    """The real episode, recording which frames each camera is asked for."""

    def __init__(self, episode):
        self._ep, self.calls = episode, []

    def __getattr__(self, name):
        return getattr(self._ep, name)

    def frames(self, camera, indices=None):
        self.calls.append((camera, list(indices)))
        return self._ep.frames(camera, indices)


@pytest.fixture(scope="module")
def episode_and_truth(lerobot_dataset_root, synthetic_episodes):
    from sam3d.annotate.ingest import open_source

    ep = next(iter(open_source(lerobot_dataset_root).episodes()))
    gt = synthetic_episodes[ep.episode_index]
    cams = list(ep.camera_keys)
    masks = {c: [gt.masks[c][gt.target_of_frame(t)][t] for t in range(ep.length)] for c in cams}
    tms = {c: np.stack([token_mask(m, GRID, RULE) for m in masks[c]]) for c in cams}
    for c in cams:  # only every 6th frame has a target (keeps the test fast, exercises skipping)
        tms[c][np.arange(ep.length) % 6 != 0] = False
    return ep, cams, masks, tms


@pytest.mark.parametrize("mode", ["full", "crop"])
def test_step_streams_an_episode_into_a_store_that_verifies(tmp_path, tiny_teacher, episode_and_truth, mode):
    ep, cams, masks, tms = episode_and_truth
    rec = Recording(ep)
    step = TeacherStep(tiny_teacher, TargetConfig(input_mode=mode, batch_size=3, projection=False), GRID)
    out = step.targets(rec, tms, masks if mode == "crop" else None, cams)
    # One ascending decode per camera, only of frames with object tokens.
    assert sorted(c for c, _ in rec.calls) == sorted(cams)
    for c, idx in rec.calls:
        assert idx == sorted(idx) == [t for t in range(ep.length) if tms[c][t].any()]
    n_v = len(cams)
    assert len(out.row_tokens) == ep.length * n_v and out.token_mask.shape == (ep.length, n_v, 256)
    for t in range(ep.length):
        for v, c in enumerate(cams):
            tok = out.row_tokens[out.row(t, c)]
            assert tok.shape == (out.token_mask[t, v].sum(), tiny_teacher.dim)
            assert not (out.token_mask[t, v] & ~tms[c][t]).any()
            assert (out.windows[t * n_v + v] is None) == (not tms[c][t].any())
    if mode == "full":
        np.testing.assert_array_equal(out.token_mask, np.stack([tms[c] for c in cams], 1))
    # The same targets as calling the teacher on the decoded frames directly.
    t0 = next(t for t in range(ep.length) if tms[cams[0]][t].any())
    frame = next(iter(ep.frames(cams[0], [t0])))
    direct = tiny_teacher.targets(
        [frame], tms[cams[0]][t0][None], GRID, step.target_config, [masks[cams[0]][t0]]
    )
    np.testing.assert_allclose(out.row_tokens[out.row(t0, cams[0])], direct.tokens[0], atol=2e-5)

    # Into a store through the real writer; it verifies, and reads back.
    manifest = Manifest(
        package_version="0.1.0",
        fps=ep.fps,
        episodes=[ep.episode_index],
        cameras=cams,
        source=SourceRef(kind="lerobot", path="x", fingerprint="0" * 64, dataset_root="x"),
        teacher=step.spec(),
        steps=[],
    )
    writer = StoreWriter.create(tmp_path / "store", manifest)
    rows = []
    for t in range(ep.length):
        for v, c in enumerate(cams):
            tm = out.token_mask[t, v]
            rows.append(
                {
                    "episode_index": ep.episode_index,
                    "frame_index": t,
                    "index": t,
                    "camera": c,
                    "subtask_index": 0,
                    "has_target": bool(tm.any()),
                    "box": None,
                    "score": None,
                    "mask_height": 0,
                    "mask_width": 0,
                    "mask_rle": [],
                    "token_mask": codec.bitmap_pack(tm),
                }
            )
    sub = EpisodeSubtasks(
        episode_index=ep.episode_index,
        instruction=ep.instruction,
        length=ep.length,
        backend="rules",
        assignment="single",
        subtasks=[Subtask(text="x", target="x", start_frame=0, end_frame=ep.length - 1)],
    )
    writer.write_episode(sub, rows, out.row_tokens)
    report = verify_store(tmp_path / "store")
    assert report.exit_code == 0, [str(p) for p in report.problems]
    reader = StoreReader(tmp_path / "store")
    mask, tokens = reader.lookup([t0])
    np.testing.assert_array_equal(mask[0], out.token_mask[t0])
    expect = np.concatenate([out.row_tokens[out.row(t0, c)] for c in cams])
    np.testing.assert_allclose(tokens, expect, atol=1e-3)  # float16 pack
    assert reader.manifest.teacher.input_mode == mode and reader.manifest.teacher.patch_grid == 37


def test_step_names_the_episode_frame_and_camera_of_bad_input(tiny_teacher, episode_and_truth):
    ep, cams, masks, tms = episode_and_truth
    step = TeacherStep(tiny_teacher, TargetConfig(input_mode="crop", projection=False), GRID)
    bad = {c: list(m) for c, m in masks.items()}
    bad[cams[1]][6] = None
    with pytest.raises(
        TeacherInputError, match=f"episode {ep.episode_index} frame 6 camera {cams[1]}: crop mode needs"
    ):
        step.targets(ep, tms, bad, cams)
    with pytest.raises(TeacherInputError, match="no token masks for camera"):
        step.targets(ep, {cams[0]: tms[cams[0]]}, None, cams)
    cfg = step.config()
    assert cfg["targets"]["input_mode"] == "crop" and cfg["weights_sha256"] == tiny_teacher.weights_sha256


@pytest.mark.parametrize("mode", ["full", "crop"])
def test_step_over_the_pipeline_work_item(tiny_teacher, episode_and_truth, mode):
    """`run(work)` reads the grounding step's rows (crop mode: their RLE masks) and the frames the executor
    decoded, and gives `targets`' answer as store rows, counting the camera-frames the teacher ran on."""
    from sam3d.annotate.grounding.step import Grounded
    from sam3d.annotate.pipeline.step import EpisodeWork

    ep, cams, masks, tms = episode_and_truth
    step = TeacherStep(tiny_teacher, TargetConfig(input_mode=mode, batch_size=4, projection=False), GRID)
    rows = []
    for t in range(ep.length):
        for c in cams:
            has = bool(tms[c][t].any())
            m = masks[c][t]
            rle = codec.rle_encode(m) if has else []
            rows.append(
                dict(
                    frame_index=t,
                    camera=c,
                    has_target=has,
                    mask_rle=rle,
                    mask_height=m.shape[0],
                    mask_width=m.shape[1],
                )
            )
    token_rows = np.stack([tms[c][t] for t in range(ep.length) for c in cams])
    frames = {c: np.stack(list(ep.frames(c))) for c in cams}
    work = EpisodeWork(
        ep, frames, tuple(cams), 0, {"grounding": Grounded(rows, token_rows, [None] * len(rows))}
    )
    out = step.run(work)
    want = step.targets(ep, tms, masks if mode == "crop" else None, cams)
    assert out.calls == {"teacher": int(token_rows.any(axis=1).sum())} and set(out.seconds) == {"teacher"}
    np.testing.assert_array_equal(out.value.token_masks, want.token_mask.reshape(-1, GRID.tokens_per_camera))
    for got, ref in zip(out.value.tokens, want.row_tokens, strict=True):
        np.testing.assert_array_equal(got, ref)
    rec = step.record()
    assert (rec.name, rec.version) == ("teacher", "1+1") and rec.config == step.config()
    assert rec.weight_hashes == {tiny_teacher.info.name: tiny_teacher.weights_sha256}
